"""The calibration service: sessions, fits, the versioned store, and mag/raw → mag/corrected.

- Subscribes to `{ns}/dev/*/mag/raw` (and `imu` for the accelerometer) of every device.
- Applies each device's active fit to every raw sample and publishes `mag/corrected` with the
  fit's version; a newly activated fit (by a session, an import, or another process writing the
  store) applies from the next block on.
- Answers `{ns}/dev/{dev}/calibration`: the active fit; `?version=N` that fit; `?history` every
  fit, one reply each, newest first (messages.CalibrationRecord).
- With in-use calibration on (`in_use`), checks the active fit at each stance and estimates a
  walk fit per device (services/calibration/in_use.py): `calibration/health`,
  `calibration/candidate`, and the `alerts` of the status details.
- Answers `{ns}/dev/{dev}/calibration/session?action=start|status|stop|cancel|import` (JSON):
  start begins collecting with live coverage; stop fits, gates, stores and activates; a refused
  fit leaves the active one as it was and says why.
- Several instances over one store file share the devices: each device is served (corrected,
  collected, answered for) by one live instance, chosen by rendezvous hashing over the
  instances' liveliness tokens (common.placement). An instance that loses a device writes its
  session's samples to the store and lets it go; the new owner takes the session up from the
  store TAKEOVER_WAIT_S later (at once when the old owner is gone: its last second of samples is
  in the store), so a session goes on when its instance dies.
"""

from __future__ import annotations

import datetime as dt
import json
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import zenoh

from common import bulk_decode, bus, keys, messages, placement
from common.bus import BusSettings
from common.calibration import CalibrationRefused, calibrate
from common.calibration.calibrate import SESSION_METHODS, Calibration
from common.calibration.corrected_payload import CorrectedEncoder
from common.calibration.field import GeomagneticField, given_field, igrf_field
from common.calibration.gates import check_usable
from common.calibration.in_use import InUseSettings
from common.calibration.quality import coverage
from common.limits import DEFAULT_LIMITS, Limits, check_message, check_size
from services.calibration.in_use import InUseHook
from services.calibration.store import CalibrationStore, StoredFit, StoredSession
from services.devices import DeviceTable
from services.membership import LiveInstances
from services.runtime import Service

MAX_SESSION_SAMPLES = 200_000
STORE_CHECK_S = 0.5
"""How often the store is asked whether another process changed it (its active fits)."""
QUERY_ACTIONS = ("start", "status", "stop", "cancel", "import")
SERVICE_NAME = "calibration"
TAKEOVER_WAIT_S = 1.5
"""How long a new owner waits before taking a device's session up from the store, when the old
owner is alive: long enough for it to write what it collected since its last save."""


@dataclass
class Session:
    """Samples collected for one device since `start`."""

    started: float
    method: str
    field: GeomagneticField | None
    params: dict[str, str] = field(default_factory=dict)
    mag: list[np.ndarray] = field(default_factory=list)
    mag_counter: list[np.ndarray] = field(default_factory=list)
    acc: dict[int, np.ndarray] = field(default_factory=dict)
    count: int = 0
    unsaved: list[tuple[str, np.ndarray, np.ndarray]] = field(default_factory=list)
    resumed: int = 0

    def add_mag(self, block: messages.MagBlock) -> None:
        """Keep a block's readings and counters, up to MAX_SESSION_SAMPLES in all."""
        self._keep_mag(block.counter, block.magnetic_field, save=True)

    def _keep_mag(self, counters: np.ndarray, vectors: np.ndarray, save: bool) -> None:
        room = MAX_SESSION_SAMPLES - self.count
        if room <= 0:
            return
        counters = np.asarray(counters[:room], dtype=np.int64)
        vectors = np.asarray(vectors[:room], dtype=float)
        self.mag.append(vectors)
        self.mag_counter.append(counters)
        self.count += len(counters)
        if save:
            self.unsaved.append(("mag", counters, vectors))

    def add_imu(self, block: messages.ImuBlock) -> None:
        """Keep a block's accelerometer readings by packet counter."""
        self._keep_acc(block.counter, block.acc, save=True)

    def _keep_acc(self, counters: np.ndarray, vectors: np.ndarray, save: bool) -> None:
        if len(self.acc) >= MAX_SESSION_SAMPLES:
            return
        for counter, acc in zip(counters, vectors, strict=True):
            self.acc[int(counter)] = acc
        if save:
            self.unsaved.append(("acc", np.asarray(counters, dtype=np.int64), np.asarray(vectors)))

    def restore(self, blocks: list[tuple[str, np.ndarray, np.ndarray]]) -> None:
        """Take back the samples a stored session held (after a restart of the service)."""
        for kind, counters, vectors in blocks:
            if kind == "mag":
                self._keep_mag(counters, vectors, save=False)
            else:
                self._keep_acc(counters, vectors, save=False)
        self.resumed = self.count

    def take_unsaved(self) -> list[tuple[str, np.ndarray, np.ndarray]]:
        """The blocks added since the last call, for the store."""
        blocks, self.unsaved = self.unsaved, []
        return blocks

    def samples(self) -> tuple[np.ndarray, np.ndarray | None]:
        """Magnetometer (n, 3) and, when every sample has one, the matching accelerometer."""
        if not self.mag:
            return np.zeros((0, 3)), None
        mag = np.concatenate(self.mag)
        counters = np.concatenate(self.mag_counter)
        rows = [self.acc.get(int(c)) for c in counters]
        if rows and all(r is not None for r in rows):
            return mag, np.asarray(rows, dtype=float)
        return mag, None


def session_coverage(mag: np.ndarray, active: StoredFit | None) -> float:
    """Live coverage: directions through the active fit, else about the bounding-box centre."""
    if len(mag) == 0:
        return 0.0
    if active is not None:
        directions = active.calibration.apply(mag)
    else:
        low, high = mag.min(axis=0), mag.max(axis=0)
        half = np.where(high > low, (high - low) / 2, 1.0)
        directions = (mag - (high + low) / 2) / half
    return coverage(directions)


def _number(params: dict[str, str], name: str, default: float | None = None) -> float:
    """A query parameter as a float; ValueError naming the parameter otherwise."""
    if name not in params and default is not None:
        return default
    try:
        return float(params[name])
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {params[name]!r}") from None


def field_from_params(
    params: dict[str, str], default: GeomagneticField | None
) -> GeomagneticField | None:
    """field_ut=B, or lat=..;lon=..[;alt_m=..][;date=YYYY-MM-DD]; else the service default."""
    if "field_ut" in params:
        return given_field(_number(params, "field_ut"))
    if "lat" in params or "lon" in params:
        if "lat" not in params or "lon" not in params:
            raise ValueError("lat and lon go together")
        date = dt.date.today()
        if "date" in params:
            try:
                date = dt.date.fromisoformat(params["date"])
            except (TypeError, ValueError):
                raise ValueError(f"date must be YYYY-MM-DD, got {params['date']!r}") from None
        return igrf_field(
            _number(params, "lat"), _number(params, "lon"), _number(params, "alt_m", 0.0), date
        )
    return default


RECENT_RAW = 512
"""Raw readings kept per device to check a fit's corrected magnitude before activating it."""


@dataclass
class DeviceState:
    """What the service keeps per device between messages: its mag/corrected publisher (made
    on the first corrected block) and its most recent raw readings."""

    publisher: Any = None
    raw_ring: np.ndarray = field(default_factory=lambda: np.empty((RECENT_RAW, 3)))
    raw_kept: int = 0
    encoder: CorrectedEncoder | None = None

    def encoder_for(self, device: str, unit: str, version: int) -> CorrectedEncoder:
        """The packer of this device's one-sample corrected payloads for fit ``version``."""
        encoder = self.encoder
        if (
            encoder is None
            or encoder.version != version
            or encoder.unit != unit
            or encoder.device != device
        ):
            encoder = self.encoder = CorrectedEncoder(device, unit, version)
        return encoder

    def keep_raw(self, readings: np.ndarray) -> None:
        """Keep the newest RECENT_RAW readings (a ring: nothing is copied but the readings)."""
        ring = self.raw_ring
        for row in readings[-RECENT_RAW:]:
            ring[self.raw_kept % RECENT_RAW] = row
            self.raw_kept += 1

    def keep_one(self, reading: Sequence[float]) -> None:
        """``keep_raw`` of one reading given as three floats."""
        self.raw_ring[self.raw_kept % RECENT_RAW] = reading
        self.raw_kept += 1

    @property
    def recent_raw(self) -> np.ndarray:
        """The newest RECENT_RAW readings at most, oldest first, (k, 3)."""
        if self.raw_kept <= RECENT_RAW:
            return self.raw_ring[: self.raw_kept].copy()
        start = self.raw_kept % RECENT_RAW
        return np.concatenate((self.raw_ring[start:], self.raw_ring[:start]))


@dataclass(frozen=True, slots=True)
class SteadyCorrection:
    """How the lone samples of one mag/raw key were last corrected: the device, the name its
    payloads give, its state with the encoder used, and the fit. Used again for the key's next
    lone sample while ``CalibrationService._still_steady`` holds, without the checks and lookups
    that found them."""

    device: str
    named: str
    state: DeviceState
    encoder: CorrectedEncoder
    fit: StoredFit


class CalibrationService:
    """One running calibration service over a store file."""

    def __init__(
        self,
        store_path: str,
        bus: BusSettings | None = None,
        *,
        instance: str | None = None,
        field: GeomagneticField | None = None,
        limits: Limits = DEFAULT_LIMITS,
        in_use: InUseSettings | None = None,
    ) -> None:
        self.default_field = field
        self.service = Service(SERVICE_NAME, bus, instance=instance, limits=limits)
        self.devices: DeviceTable[DeviceState] = DeviceTable(
            limits.max_devices, limits.device_idle_s
        )
        self.ns = self.service.namespace
        self.store = CalibrationStore(store_path)
        self.lock = threading.Lock()
        self.sessions: dict[str, Session] = {}
        # A session enters or leaves `sessions` together with its rows in the store, so that
        # adoption never takes up a session that a stop or cancel is ending.
        self.session_changes = threading.RLock()
        self.active: dict[str, StoredFit | None] = {}
        self.announced: dict[str, int] = {}
        self.last_result: dict[str, dict] = {}
        self._data_version: int | None = None
        self.in_use = InUseHook(self, field, in_use) if in_use is not None else None
        self._store_checked = -float("inf")
        self._imu_subscriptions: dict[str, Any] = {}
        self._arrived_mag: list[tuple[str, bytes]] = []
        self._steady: dict[str, SteadyCorrection] = {}
        self.instance = self.service.instance
        self.instances: set[str] = {self.instance}
        self._owners: dict[str, str | None] = {}
        self._adopt_at = 0.0
        self._membership: LiveInstances | None = None

    # devices shared between instances ---------------------------------------------------------
    def owns(self, device: str) -> bool:
        """Whether this instance serves ``device`` among the live instances."""
        with self.lock:
            owner = self._owners.get(device)
            if owner is None:
                owner = placement.owner(device, self.instances)
                if len(self._owners) < 2 * self.service.limits.max_devices:
                    self._owners[device] = owner
        return owner == self.instance

    def set_instances(self, instances: set[str]) -> None:
        """A new live set: sessions of devices that went to another instance are written to the
        store and let go; those that came here are taken up (adopt_sessions)."""
        with self.lock:
            gone = self.instances - instances
            self.instances = set(instances) | {self.instance}
            self._owners.clear()
            given = [
                d for d in self.sessions if placement.owner(d, self.instances) != self.instance
            ]
            # A dead owner wrote its sessions every second: take them up at once.
            self._adopt_at = time.monotonic() + (0.0 if gone else TAKEOVER_WAIT_S)
        for device in given:
            self.give_session(device)
        self.adopt_sessions()

    def give_session(self, device: str) -> None:
        """Write a session's unsaved samples to the store and stop collecting it here."""
        with self.session_changes:
            with self.lock:
                session = self.sessions.pop(device, None)
            if session is None:
                return
            blocks = session.take_unsaved()
            if blocks:
                self.store.append_session_samples(device, blocks)
            self._follow_imu(device, False)
        self.service.count("sessions_given")
        self.service.log.info("session_given device=%s samples=%d", device, session.count)

    def adopt_sessions(self) -> None:
        """Take up, from the store, the sessions of devices this instance serves and does not
        collect yet (after a restart, or from an instance that left or lost them)."""
        if time.monotonic() < self._adopt_at:
            return
        for device in self.store.session_devices():
            with self.session_changes:
                with self.lock:
                    held = device in self.sessions
                if held or not self.owns(device):
                    continue
                stored = self.store.session(device)
                if stored is not None:
                    self._resume(stored)

    # active fits ------------------------------------------------------------------------------
    def _refresh_if_store_changed(self) -> None:
        now = time.monotonic()
        if now - self._store_checked < STORE_CHECK_S:
            return
        self._store_checked = now
        version = self.store.data_version()
        if version != self._data_version:
            self._data_version = version
            with self.lock:
                self.active.clear()

    def active_fit(self, device: str) -> StoredFit | None:
        """The device's active fit (re-read when the store changed), or None."""
        self._refresh_if_store_changed()
        with self.lock:
            fit = self.active.get(device)
            loaded = device not in self.active
            if loaded:
                fit = self.active[device] = self.store.active(device)
        if loaded and fit is not None:
            self._announce(fit)
        return fit

    def _set_active(self, fit: StoredFit) -> None:
        with self.lock:
            self.active[fit.device] = fit
        self._announce(fit)

    def _announce(self, fit: StoredFit) -> None:
        """Put a fit that became the device's active one (promoted here, activated by another
        process, or first used for a device) on ``{ns}/dev/{dev}/calibration``, once per version,
        so that recordings and live views hold the calibration in force."""
        with self.lock:
            if self.announced.get(fit.device) == fit.version:
                return
            self.announced[fit.device] = fit.version
        try:
            self.service.put(keys.calibration(self.ns, fit.device), fit.to_record())
        except Exception as exc:  # no session yet or closing: the fit stays queryable
            self.service.log.warning(
                "fit_not_announced device=%s version=%d error=%r", fit.device, fit.version, exc
            )
            with self.lock:
                self.announced.pop(fit.device, None)
            return
        self.service.log.info("fit_announced device=%s version=%d", fit.device, fit.version)

    def promote(self, device: str, cal: Calibration, source: str) -> StoredFit:
        """Store a fit that passed the gates as the device's next version and activate it."""
        fit = self.store.add(device, cal, source)
        self._data_version = self.store.data_version()
        self._set_active(fit)
        self.service.count("fits_stored")
        self.service.log.info(
            "fit_stored device=%s version=%d method=%s spread_percent=%.3f",
            device,
            fit.version,
            cal.method,
            cal.quality["magnitude_spread_percent"],
        )
        return fit

    # data path --------------------------------------------------------------------------------
    def on_mag_payload(self, key: str, payload: bytes) -> None:
        """A mag/raw payload, kept for the next ``flush_mag``."""
        check_size("mag", len(payload), self.service.limits)
        self._arrived_mag.append((key, payload))

    def flush_mag(self) -> None:
        """Take the mag/raw payloads the subscription took off its channel at once. A device's
        lone sample that only needs correcting goes through ``_correct_rows``; the rest are
        decoded together (common.bulk_decode.decode_blocks, a device's samples joined into one
        block), each block through ``on_mag``; a payload or block that fails is rejected on its
        key."""
        arrived, self._arrived_mag = self._arrived_mag, []
        if self.in_use is None and arrived:
            arrived = self._correct_rows(arrived)
        for key, block in self.service.blocks_of(arrived, "mag"):
            try:
                self.on_mag(key, block)
            except (messages.PayloadError, ValueError) as exc:
                self.service.reject(key, exc)

    def _lone_sample_device(self, key: str, count: int) -> str | None:
        """The device of ``key`` when its ``count`` payloads of a flush are one sample that only
        needs correcting here: the device served by this instance, with no session collecting;
        else None."""
        if count != 1:
            return None
        parsed = keys.parse_device_key(self.ns, key)
        if parsed is None or not self.owns(parsed[0]):
            return None
        with self.lock:
            collecting = parsed[0] in self.sessions
        return None if collecting else parsed[0]

    def _correct_rows(self, arrived: list[tuple[str, bytes]]) -> list[tuple[str, bytes]]:
        """Correct and publish, straight from the rows of one bulk read, the lone samples of
        devices that only need correcting (``_lone_sample_device``): what ``on_mag`` does with
        their one-sample blocks, without making them. A key corrected so before, whose device,
        state, encoder and fit still hold (``_still_steady``), goes without looking them up
        again. Returns the payloads left for the block path (other devices', and those the bulk
        read did not accept)."""
        self._refresh_if_store_changed()
        per_key: dict[str, list[bytes]] = {}
        for key, payload in arrived:
            per_key.setdefault(key, []).append(payload)
        steady = self._steady
        lone: dict[str, SteadyCorrection | str] = {}
        for key, payloads in per_key.items():
            if len(payloads) != 1:
                continue
            known = steady.get(key)
            if known is not None and self._still_steady(known):
                lone[key] = known
            elif (device := self._lone_sample_device(key, 1)) is not None:
                lone[key] = device
        if not lone:
            return arrived
        left = [(key, payload) for key, payload in arrived if key not in lone]
        columns = bulk_decode.decode_columns([per_key[key][0] for key in lone], "mag")
        accepted = columns.accepted.tolist()
        t_device, counter, t_host = (
            columns.column(name).tolist() for name in ("t_device", "counter", "t_host")
        )
        readings = columns.column("magnetic_field").tolist()
        named = columns.texts("device")
        corrected = 0
        for row, (key, known) in enumerate(lone.items()):
            if not accepted[row]:
                left.append((key, per_key[key][0]))
                continue
            reading = readings[row]
            try:
                if type(known) is SteadyCorrection and known.named == named[row]:
                    known.state.keep_one(reading)
                    field = known.fit.calibration.apply_one(*reading)
                    payload = known.encoder.encode(t_device[row], counter[row], t_host[row], field)
                    known.state.publisher.put(payload, counter[row])
                    corrected += 1
                    continue
                device = known.device if type(known) is SteadyCorrection else known
                state, _ = self.devices.get(device, DeviceState)
                state.keep_one(reading)
                fit = self._correct_one(device, state, named[row], reading,
                                        t_device[row], counter[row], t_host[row])  # fmt: skip
                if fit is not None and state.encoder is not None:
                    steady[key] = SteadyCorrection(device, named[row], state, state.encoder, fit)
            except (messages.PayloadError, ValueError) as exc:
                self.service.reject(key, exc)
        if corrected:
            self.service.count("corrected_samples", corrected)
        return left

    def _still_steady(self, known: SteadyCorrection) -> bool:
        """Whether the lone samples of a key corrected as ``known`` are still corrected so:
        its device owned here by the live instances, collecting no session, with the same state
        (not expired; heard from now on) and the same active fit."""
        device = known.device
        return (
            self._owners.get(device) == self.instance
            and device not in self.sessions
            and self.active.get(device) is known.fit
            and self.devices.find(device) is known.state
        )

    def _correction(self, device: str, state: DeviceState, samples: int) -> StoredFit | None:
        """The active fit that corrects ``samples`` samples of ``device``, counted, with the
        device's mag/corrected publisher made on first use; None, counted as raw without a fit,
        when the device has none."""
        fit = self.active_fit(device)
        if fit is None:
            self.service.count("raw_without_fit", samples)
            return None
        if state.publisher is None:
            state.publisher = self.service.publisher(keys.mag_corrected(self.ns, device))
        self.service.count("corrected_samples", samples)
        return fit

    def _correct_one(
        self,
        device: str,
        state: DeviceState,
        named: str,
        reading: Sequence[float],
        t_device: float,
        counter: int,
        t_host: float,
    ) -> StoredFit | None:
        """One raw ``reading`` (three floats) of ``device`` (its payload's device field
        ``named``), corrected by the active fit and published as a packed one-sample payload;
        the fit, None when the device has none."""
        fit = self._correction(device, state, 1)
        if fit is None:
            return None
        corrected = fit.calibration.apply_one(*reading)
        encoder = state.encoder_for(named, fit.calibration.field.unit, fit.version)
        state.publisher.put(encoder.encode(t_device, counter, t_host, corrected), counter)
        return fit

    def on_mag(self, key: str, block: messages.MagBlock) -> None:
        """A mag/raw block: into the session if one is collecting, corrected if a fit is active."""
        parsed = keys.parse_device_key(self.ns, key)
        if parsed is None:
            raise ValueError(f"unexpected key {key}")
        device = parsed[0]
        if not self.owns(device):
            return
        state, _ = self.devices.get(device, DeviceState)
        state.keep_raw(block.magnetic_field)
        if self.in_use is not None:
            self.in_use.offer(device, block)
        with self.lock:
            session = self.sessions.get(device)
            if session is not None:
                session.add_mag(block)
        if len(block) == 1:
            self._correct_one(device, state, block.device, block.magnetic_field[0].tolist(),
                              float(block.t_device[0]), int(block.counter[0]),
                              float(block.t_host[0]))  # fmt: skip
            return
        fit = self._correction(device, state, len(block))
        if fit is None:
            return
        corrected = fit.calibration.apply(block.magnetic_field)
        out = messages.MagBlock(
            device=block.device,
            t_device=block.t_device,
            counter=block.counter,
            t_host=block.t_host,
            magnetic_field=corrected,
            unit=fit.calibration.field.unit,
            calibration_version=fit.version,
        )
        state.publisher.put(out)

    def on_imu_payload(self, key: str, payload: bytes) -> None:
        """An imu payload: decoded and checked only while a session collects for its device or
        in-use calibration runs (an idle service does not pay for decoding)."""
        parsed = keys.parse_device_key(self.ns, key)
        if parsed is None or (self.in_use is None and parsed[0] not in self.sessions):
            return
        if not self.owns(parsed[0]):
            return
        check_size("imu", len(payload), self.service.limits)
        block = messages.decode(payload, "imu")
        check_message(block, self.service.limits)
        self.on_imu(key, block)

    def _follow_imu(self, device: str, follow: bool) -> None:
        """Subscribe to ``device``'s imu while a session collects for it (without in-use
        calibration, an idle service takes no imu off the bus at all)."""
        if self.in_use is not None or self.service.session is None:
            return
        with self.lock:
            subscription = self._imu_subscriptions.pop(device, None)
            if follow and subscription is None:
                subscription = self.service.subscribe(
                    keys.imu(self.ns, device), self.on_imu_payload, kind=None
                )
            if follow:
                self._imu_subscriptions[device] = subscription
        if not follow and subscription is not None:
            self.service.unsubscribe(subscription)

    def on_imu(self, key: str, block: messages.ImuBlock) -> None:
        """An imu block: its accelerometer readings into the session if one is collecting."""
        parsed = keys.parse_device_key(self.ns, key)
        if parsed is None:
            return
        if self.in_use is not None:
            self.in_use.offer(parsed[0], block)
        with self.lock:
            session = self.sessions.get(parsed[0])
            if session is not None:
                session.add_imu(block)

    # queries ----------------------------------------------------------------------------------
    def _device_of(self, query: zenoh.Query, suffix: str) -> str:
        key = str(query.key_expr)
        prefix = f"{self.ns}/dev/"
        if not key.startswith(prefix) or not key.endswith(suffix):
            raise ValueError(f"unexpected key {key}")
        return keys.validate_name(key[len(prefix) : -len(suffix)], "device name")

    def _fits_of(self, device: str, params: dict[str, str], wildcard: bool) -> list[StoredFit]:
        """What a calibration query asks of one device; for a wildcard query a device without
        what is asked gives nothing instead of an error."""
        if "history" in params:
            return self.store.history(device)
        if "version" in params:
            try:
                version = int(params["version"])
            except ValueError:
                raise ValueError(f"version must be an integer, got {params['version']!r}") from None
            fit = self.store.get(device, version)
            if fit is None and not wildcard:
                raise ValueError(f"device {device} has no calibration version {version}")
            return [fit] if fit is not None else []
        fit = self.active_fit(device)
        if fit is None and not wildcard:
            raise ValueError(f"device {device} has no active calibration")
        return [fit] if fit is not None else []

    def on_calibration_query(self, query: zenoh.Query) -> None:
        """Reply the active fit, ``?version=N`` or ``?history`` (newest first), each reply on
        its device's own key; a key expression with wildcards (``{ns}/dev/*/calibration``)
        is answered once per matching device the store knows."""
        params = bus.query_params(query)
        asked = query.key_expr
        if any(c in str(asked) for c in "*$"):
            devices = [
                d
                for d in self.store.devices()
                if asked.intersects(zenoh.KeyExpr(keys.calibration(self.ns, d))) and self.owns(d)
            ]
            wildcard = True
        else:
            devices = [self._device_of(query, "/calibration")]
            wildcard = False
            if not self.owns(devices[0]):
                return
        for device in devices:
            key = keys.calibration(self.ns, device)
            for fit in self._fits_of(device, params, wildcard):
                query.reply(key, messages.encode(fit.to_record()), encoding=bus.MESSAGE_ENCODING)
        self.service.count("calibration_queries")

    def on_session_query(self, query: zenoh.Query) -> None:
        """Run one session action (start, status, stop, cancel, import); reply JSON."""
        device = self._device_of(query, "/calibration/session")
        if not self.owns(device):
            return
        params = bus.query_params(query)
        action = params.get("action", "status")
        if action not in QUERY_ACTIONS:
            raise ValueError(f"unknown action {action!r}; one of {', '.join(QUERY_ACTIONS)}")
        handler = getattr(self, f"_session_{action}")
        answer = handler(device, params, query)
        query.reply(
            keys.calibration_session(self.ns, device),
            json.dumps(answer).encode(),
            encoding="application/json",
        )

    def _status_of(self, device: str) -> dict:
        with self.lock:
            session = self.sessions.get(device)
            mag = np.concatenate(session.mag) if session and session.mag else np.zeros((0, 3))
            acc_count = len(session.acc) if session else 0
        active = self.active_fit(device)
        answer = {
            "device": device,
            "state": "collecting" if session else "idle",
            "active_version": active.version if active else None,
            "last_result": self.last_result.get(device),
            "imu_followed": self.in_use is not None or device in self._imu_subscriptions,
        }
        if session:
            answer.update(
                samples=len(mag),
                imu_samples=acc_count,
                coverage=session_coverage(mag, active),
                elapsed_s=time.time() - session.started,
                method=session.method,
                resumed_samples=session.resumed,
            )
        return answer

    def _session_start(self, device: str, params: dict, _query) -> dict:
        method = params.get("method", "auto")
        if method not in SESSION_METHODS:
            raise ValueError(f"unknown method {method!r}; one of {', '.join(SESSION_METHODS)}")
        field_spec = field_from_params(params, self.default_field)
        kept = {k: v for k, v in params.items() if k != "action"}
        session = Session(started=time.time(), method=method, field=field_spec, params=kept)
        with self.session_changes:
            self.store.save_session(device, session.started, method, kept)
            with self.lock:
                self.sessions[device] = session
            self._follow_imu(device, True)
        self.service.log.info("session_started device=%s method=%s", device, method)
        return self._status_of(device)

    def _session_status(self, device: str, _params: dict, _query) -> dict:
        return self._status_of(device)

    def _session_cancel(self, device: str, _params: dict, _query) -> dict:
        with self.session_changes:
            with self.lock:
                self.sessions.pop(device, None)
            self.store.delete_session(device)
            self._follow_imu(device, False)
        return self._status_of(device)

    def _session_stop(self, device: str, _params: dict, _query) -> dict:
        with self.session_changes:
            with self.lock:
                session = self.sessions.pop(device, None)
            if session is None:
                raise ValueError(f"device {device} has no calibration session; start one first")
            self.store.delete_session(device)
            self._follow_imu(device, False)
        mag, acc = session.samples()
        try:
            cal = calibrate(mag, acc, session.field, method=session.method)
        except CalibrationRefused as exc:
            self.service.count("fits_refused")
            self.service.log.warning(
                "fit_refused device=%s code=%d reason=%s", device, exc.code, exc
            )
            result = {"accepted": False, "samples": len(mag), **exc.as_dict()}
            self.last_result[device] = result
            return {**self._status_of(device), "result": result}
        fit = self.promote(device, cal, f"session {time.strftime('%Y-%m-%dT%H:%M:%S')}")
        result = {"accepted": True, "version": fit.version, "samples": len(mag), **fit.as_dict()}
        self.last_result[device] = {"accepted": True, "version": fit.version}
        return {**self._status_of(device), "result": result}

    def save_sessions(self) -> None:
        """Write the samples sessions collected since the last call into the store."""
        with self.session_changes:
            with self.lock:
                pending = [(d, s.take_unsaved()) for d, s in self.sessions.items()]
            for device, blocks in pending:
                if blocks:
                    self.store.append_session_samples(device, blocks)

    def _resume(self, stored: StoredSession) -> None:
        """Go on collecting a session the store holds."""
        try:
            field_spec = field_from_params(stored.params, self.default_field)
        except ValueError as exc:
            self.service.log.warning("session_lost device=%s reason=%s", stored.device, exc)
            self.store.delete_session(stored.device)
            return
        session = Session(stored.started, stored.method, field_spec, stored.params)
        session.restore(stored.blocks)
        with self.lock:
            if stored.device in self.sessions:
                return
            self.sessions[stored.device] = session
        self._follow_imu(stored.device, True)
        self.service.count("sessions_resumed")
        self.service.log.info(
            "session_resumed device=%s samples=%d started=%s",
            stored.device,
            session.count,
            time.strftime("%Y-%m-%dT%H:%M:%S", time.localtime(stored.started)),
        )

    def admit(self, key: str) -> None:
        """Refuse a sample of a new device when the table is full, before decoding it."""
        parsed = keys.parse_device_key(self.ns, key)
        if parsed is not None:
            self.devices.admit(parsed[0])

    def expire_devices(self) -> None:
        """Forget idle devices (unless collecting a session): publisher, cached fit, results."""
        for name, state in self.devices.expire():
            with self.lock:
                if name in self.sessions:
                    continue
                self.active.pop(name, None)
                self.last_result.pop(name, None)
            self._steady = {k: v for k, v in self._steady.items() if v.device != name}
            if state.publisher is not None:
                self.service.drop_publisher(state.publisher)
            self.service.count("devices_expired")
            self.service.log.info("device=%s expired", name)

    def _check_against_recent(self, device: str, fits: list) -> None:
        """ValueError when the fit an import would activate does not bring this device's recent
        raw readings to its field magnitude (gates.check_usable)."""
        if device not in self.devices or not fits:
            return
        state, _ = self.devices.get(device, DeviceState)
        if len(state.recent_raw) < 50:
            return
        chosen = next((f for f in fits if isinstance(f, dict) and f.get("active")), fits[-1])
        cal = Calibration.from_dict(chosen)
        check_usable(cal.hard_iron, cal.soft_iron, cal.field.magnitude, raw=state.recent_raw)

    def _session_import(self, device: str, params: dict, query) -> dict:
        payload = query.payload
        if payload is None:
            raise ValueError("import needs a JSON list of fits as the query payload")
        try:
            fits = json.loads(payload.to_bytes())
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ValueError(f"import payload is not a JSON list of fits: {exc}") from None
        if not isinstance(fits, list):
            raise ValueError("import payload must be a JSON list of fits")
        if "activate" in params:
            try:
                self._check_against_recent(device, fits)
            except ValueError as exc:
                raise ValueError(f"refused to activate: {exc}") from None
        stored = self.store.import_fits(fits, device=device, activate="activate" in params)
        self._data_version = None
        self._store_checked = -float("inf")
        return {"imported": [f.version for f in stored], **self._status_of(device)}

    # lifecycle --------------------------------------------------------------------------------
    def details(self) -> dict:
        """Status details: the store file, devices in a session, active version per device, the
        live calibration instances sharing the devices."""
        with self.lock:
            sessions = sorted(self.sessions)
            active = {d: (f.version if f else None) for d, f in self.active.items()}
            instances = sorted(self.instances)
        return {
            "store": str(self.store.path),
            "sessions": sessions,
            "active_versions": active,
            "instances": instances,
        }

    def run(self) -> int:
        """Serve until stopped (the bulk reader's compiled code loaded before the session
        opens); status and liveliness are declared once the queries are served, so a client that
        finds this instance in status can start a session at once. The exit status."""
        service = self.service
        service.add_details(self.details)
        service.add_periodic(self.expire_devices)
        service.add_periodic(self.save_sessions)
        service.add_periodic(self.adopt_sessions)
        if self.in_use is not None:
            service.add_details(self.in_use.details)
            service.add_closer(self.in_use.stop)
            self.in_use.start()
        service.add_closer(self.store.close)
        service.add_closer(self.save_sessions)
        bulk_decode.load()
        service.start(announce=False, status=False)
        try:
            assert service.session is not None
            self._membership = LiveInstances(
                service.session, self.ns, SERVICE_NAME, self.instance, self.set_instances
            )
            service.add_closer(self._membership.close)
            self._membership.start()
            self.adopt_sessions()
            service.subscribe(
                keys.all_devices(self.ns, "mag/raw"),
                self.on_mag_payload,
                kind=None,
                admit=self.admit,
                flush=self.flush_mag,
            )
            if self.in_use is not None:
                service.subscribe(keys.all_devices(self.ns, "imu"), self.on_imu_payload, kind=None)
            service.queryable(f"{self.ns}/dev/*/calibration", self.on_calibration_query)
            service.queryable(f"{self.ns}/dev/*/calibration/session", self.on_session_query)
            service.announce()
            service.log.info("serving store=%s", self.store.path)
            service.wait()
        finally:
            service.close()
        return 0

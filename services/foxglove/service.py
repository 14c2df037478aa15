"""`magstep foxglove`: every device stream of the bus, live, for the Foxglove app.

A Service like the others (liveliness, status). It subscribes to ``{ns}/dev/**`` through a
RingChannel drained by one thread (a slow Foxglove client never holds back the bus; the SDK drops
the oldest data for a client whose backlog is full), converts each payload with
``common.foxglove`` (the same channels as in recordings) and logs it on a ``foxglove-sdk``
channel of its own context, served by the SDK's WebSocket server (protocol ``foxglove.sdk.v1``).
When a device's mag/corrected names a calibration version not yet sent, the fit is asked for on
``{ns}/dev/{dev}/calibration?version=N`` and sent on ``{ns}/dev/{dev}/calibration/foxglove``.
"""

from __future__ import annotations

import logging
import sys
import threading
from typing import Any

import foxglove
import msgpack
import zenoh

from common import bus, keys
from common.bus import BusSettings
from common.foxglove import FoxgloveConverter, FoxgloveSchema
from services.calibration.client import fit_version
from services.runtime import Service

log = logging.getLogger("magstep.foxglove")

QUEUE = 8192
BACKLOG = 1024
MAX_CHANNELS = 1024
QUERY_TIMEOUT_S = 10.0
CONVERTED_KINDS = ("pose", "imu", "mag", "calibration")


class FoxgloveBridge:
    """Bus payloads into foxglove-sdk channels of one Context."""

    def __init__(self, service: Service, context: foxglove.Context) -> None:
        self.service = service
        self.context = context
        self.converter = FoxgloveConverter()
        self.channels: dict[str, foxglove.Channel] = {}
        self.calibration_versions: dict[str, int] = {}
        self._fetching: set[str] = set()
        self._fetch_lock = threading.Lock()

    def channel(self, topic: str, schema: FoxgloveSchema) -> foxglove.Channel | None:
        """The channel of a topic, made on first use; None past MAX_CHANNELS."""
        channel = self.channels.get(topic)
        if channel is None:
            if len(self.channels) >= MAX_CHANNELS:
                self.service.count("channels_refused")
                return None
            channel = self.channels[topic] = foxglove.Channel(
                topic,
                schema=foxglove.Schema(
                    name=schema.name, encoding=schema.encoding, data=schema.data
                ),
                message_encoding=schema.message_encoding,
                context=self.context,
            )
            log.info("channel topic=%s schema=%s", topic, schema.name)
        return channel

    def forward(self, key: str, payload: bytes) -> None:
        """Convert one payload received on ``key`` and log it; a malformed one is counted."""
        try:
            body = msgpack.unpackb(payload, raw=False)
        except Exception:  # msgpack raises several unrelated types on corrupt input
            body = None
        skipped = self.converter.skipped
        known = isinstance(body, dict) and body.get("type") in CONVERTED_KINDS
        converted, failed = [], 0
        if known:
            try:
                converted = self.converter.convert(key, body)
            except RecursionError:  # a map nested past what the converter's recursion allows
                failed = 1
                self.service.rejections.record(key, "nested_too_deep", "map nested too deep")
        refused = self.converter.skipped - skipped + failed
        if not known or refused:
            self.service.count("rejected", max(1, refused))
            log.warning("rejected key=%s bytes=%d", key, len(payload))
        for message in converted:
            channel = self.channel(message.topic, message.schema)
            if channel is not None:
                channel.log(message.data, log_time=message.log_time_ns)
        self.service.count("forwarded", len(converted))
        version = body.get("calibration_version") if isinstance(body, dict) else None
        if key.endswith("/mag/corrected") and _is_version(version):
            self._calibration_seen(key, version)
        elif known and body["type"] == "calibration" and _is_version(body.get("version")):
            parsed = keys.parse_device_key(self.service.namespace, key)
            if parsed is not None:
                self.calibration_versions[parsed[0]] = body["version"]

    def _calibration_seen(self, key: str, version: int) -> None:
        """Fetch a device's fit ``version`` once it is named; one fetch per device at a time
        (samples naming ever other versions start no more threads: the fetch in flight asks
        for the newest version named when it ends)."""
        parsed = keys.parse_device_key(self.service.namespace, key)
        if parsed is None or self.calibration_versions.get(parsed[0]) == version:
            return
        device = parsed[0]
        with self._fetch_lock:
            self.calibration_versions[device] = version
            if device in self._fetching:
                return
            self._fetching.add(device)
        threading.Thread(target=self._send_calibrations, args=(device,), daemon=True).start()

    def _send_calibrations(self, device: str) -> None:
        sent = None
        while True:
            with self._fetch_lock:
                version = self.calibration_versions.get(device)
                if version is None or version == sent:
                    self._fetching.discard(device)
                    return
            try:
                self._send_calibration(device, version)
            except Exception as exc:  # zenoh raises its own error once the session is closed
                log.warning("calibration_fetch_failed device=%s version=%d error=%s", device,
                            version, exc)  # fmt: skip
                with self._fetch_lock:
                    self._fetching.discard(device)
                return
            sent = version

    def _send_calibration(self, device: str, version: int) -> None:
        session = self.service.session
        if session is None:
            return
        payload = fit_version(session, self.service.namespace, device, version, QUERY_TIMEOUT_S)
        if payload is not None:
            self.forward(keys.calibration(self.service.namespace, device), payload)


def _is_version(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def run(bus_settings: BusSettings, instance: str | None, host: str, port: int) -> int:
    """Serve on ``host:port`` until SIGINT or SIGTERM; the exit status."""
    service = Service("foxglove", bus_settings, instance=instance)
    context = foxglove.Context()
    bridge = FoxgloveBridge(service, context)
    try:
        server = foxglove.start_server(
            name=f"magstep {service.namespace}",
            host=host,
            port=port,
            context=context,
            message_backlog_size=BACKLOG,
        )
    except Exception as exc:  # the SDK raises its own error type when the port is taken
        print(f"magstep foxglove: cannot listen on {host}:{port}: {exc}", file=sys.stderr)
        return 1
    service.add_closer(server.stop)
    service.add_details(lambda: {"port": server.port, "channels": len(bridge.channels)})
    with service:
        session = service.session
        assert session is not None
        subscriber = session.declare_subscriber(
            f"{service.namespace}/dev/**", zenoh.handlers.RingChannel(QUEUE)
        )
        service.add_closer(subscriber.undeclare)
        drain = threading.Thread(
            target=_drain, args=(service, subscriber, bridge), name="foxglove-drain", daemon=True
        )
        drain.start()
        print(f"magstep foxglove on ws://{host}:{server.port}/", flush=True)
        service.log.info("serving url=ws://%s:%d/", host, server.port)
        service.wait()
    return 0


def _drain(service: Service, subscriber: Any, bridge: FoxgloveBridge) -> None:
    while not service.stopping.is_set():
        try:
            sample = subscriber.handler.recv()
        except Exception:  # the channel closes when the subscriber is undeclared
            break
        service.count("received")
        key = str(sample.key_expr)
        if keys.parse_device_key(service.namespace, key) is None:
            continue
        try:
            bridge.forward(key, bus.sample_bytes(sample))
        except Exception:
            service.count("rejected")
            log.exception("forward_failed key=%s", key)
            continue
        service.declare_key(key)

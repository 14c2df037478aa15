"""`magstep web`: one page for people, pushed live over a WebSocket (aiohttp).

Bus side (a Service like the others: liveliness ``{ns}/alive/web/{instance}``, status queryable):
poses of every device from ``{ns}/dev/*/pose`` through a RingChannel drained by one thread (a slow
page never holds back navigation: under overload the oldest poses are skipped, the current
position catches up), liveliness of every service (a token that goes away marks its service gone
at once), and a poller that every STATUS_PERIOD_S asks every service's status, every device's
calibration session and, when the active version changed, its calibration. Devices are those with
poses and those the calibration services list in their status (they have seen their mag/raw), so
a device can be calibrated from the page before navigation runs.

HTTP side: ``/`` the page (static files shipped with the package, nothing fetched from elsewhere;
map tiles only from a configured tile URL), ``/ws`` the WebSocket (a frame of what is new at most
PUSH_HZ times a second, nothing when nothing changed), ``/api/state`` one full frame as JSON,
``POST /api/calibration/{dev}/{start|stop|cancel}`` the session commands of `magstep calib`,
allowed to operators only (``services.web.auth``); readers get 401 and nothing runs.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import threading
import time
from pathlib import Path
from typing import Any

import zenoh
from aiohttp import WSMsgType, web

from common import bus, keys, messages
from common.bus import BusSettings
from common.strict_json import json_ready
from services.calibration.client import QueryFailed, fit_version, session_query
from services.runtime import Service
from services.status import collect_status
from services.web.auth import Credentials
from services.web.replay import ReplayView
from services.web.state import LiveView, calibration_summary

log = logging.getLogger("magstep.web")

STATIC_DIR = Path(__file__).resolve().parent / "static"
PUSH_HZ = 20.0
STATUS_PERIOD_S = 1.0
POSE_QUEUE = 4096
MAX_CLIENTS = 32
SESSION_ACTIONS = ("start", "stop", "cancel")
SESSION_PARAMS = ("method", "field_ut", "lat", "lon", "alt_m")
QUERY_TIMEOUT_S = 30.0
MAX_PARAM_CHARS = 64
SELECTOR_CHARS = frozenset(";=?#&")


class PageConfig:
    """What the page is told at connection: mode, whether operator actions exist, the map."""

    def __init__(
        self,
        mode: str,
        credentials: Credentials,
        origin: tuple[float, float] | None = None,
        tile_url: str | None = None,
    ) -> None:
        self.mode = mode
        self.credentials = credentials
        self.origin = origin
        self.tile_url = tile_url

    def hello(self, replay: ReplayView | None = None) -> dict[str, Any]:
        """The first WebSocket message."""
        hello: dict[str, Any] = {
            "type": "hello",
            "mode": self.mode,
            "operator_actions": self.mode == "live" and self.credentials.configured,
            "map": None,
        }
        if self.origin is not None and self.tile_url:
            hello["map"] = {"lat": self.origin[0], "lon": self.origin[1], "tiles": self.tile_url}
        if replay is not None:
            hello["replay"] = {"start": replay.start, "end": replay.end, "file": replay.path.name}
        return hello


class BusSide:
    """The web service's bus: poses into a LiveView, liveliness, status and calibration polls."""

    def __init__(self, bus_settings: BusSettings, instance: str | None = None) -> None:
        self.bus_settings = bus_settings
        self.service = Service("web", bus_settings, instance=instance)
        self.view = LiveView()
        self.lock = threading.Lock()
        self._threads: list[threading.Thread] = []

    def start(self) -> None:
        """Open the session and start the pose drain and the poller."""
        self.service.add_details(self.details)
        service = self.service.start()
        session = service.session
        assert session is not None
        ns = service.namespace
        poses = session.declare_subscriber(
            keys.all_devices(ns, "pose"), zenoh.handlers.RingChannel(POSE_QUEUE)
        )
        alive = session.liveliness().declare_subscriber(
            keys.all_alive(ns), self._on_liveliness, history=True
        )
        service.add_closer(poses.undeclare)
        service.add_closer(alive.undeclare)
        for target, name in ((self._drain, "web-poses"), (self._poll, "web-poller")):
            thread = threading.Thread(target=target, args=(poses,), name=name, daemon=True)
            thread.start()
            self._threads.append(thread)

    def close(self) -> None:
        """Stop the threads and close the session."""
        self.service.stopping.set()
        self.service.close()
        for thread in self._threads:
            thread.join(2.0)

    def details(self) -> dict[str, Any]:
        """Status details: devices shown, points kept, devices refused past the limit."""
        with self.lock:
            return {
                "devices": len(self.view.devices),
                "track_points": sum(len(t.points) for t in self.view.devices.values()),
                "refused_devices": self.view.refused_devices,
            }

    def _drain(self, subscriber: zenoh.Subscriber) -> None:
        ns = self.service.namespace
        while not self.service.stopping.is_set():
            try:
                sample = subscriber.handler.recv()
            except Exception:  # the channel closes when the subscriber is undeclared
                break
            self.service.count("received")
            key = str(sample.key_expr)
            parsed = keys.parse_device_key(ns, key)
            try:
                if parsed is None:
                    raise messages.PayloadError("not a device pose key")
                block = messages.decode(bus.sample_bytes(sample), "pose")
            except messages.PayloadError as exc:
                self.service.count("rejected")
                log.warning("rejected key=%s reason=%s", key, exc)
                continue
            self.service.declare_key(key)
            with self.lock:
                self.view.add_pose(parsed[0], block)
            self.service.count("poses", len(block))

    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        parsed = keys.parse_alive_key(self.service.namespace, str(sample.key_expr))
        if parsed is None:
            return
        now = time.time()
        with self.lock:
            if sample.kind == zenoh.SampleKind.DELETE:
                self.view.service_gone(*parsed, now)
                log.warning("service_gone service=%s instance=%s", *parsed)
            else:
                self.view.service_alive(*parsed, now)

    def _poll(self, _subscriber: object) -> None:
        while not self.service.stopping.wait(STATUS_PERIOD_S):
            try:
                self.poll_once()
            except Exception:
                log.exception("poll_failed")

    def poll_once(self) -> None:
        """One round of status, session and calibration queries."""
        session = self.service.session
        if session is None:
            return
        ns = self.service.namespace
        entries = collect_status(session, ns, timeout_s=0.8)
        now = time.time()
        with self.lock:
            for entry in entries:
                self.view.service_status(entry, now)
                if entry["service"] == "calibration":
                    for name in listed_devices(entry.get("details")):
                        self.view.device(name)
            self.view.expire(now)
            commands = {name: track.session_commands for name, track in self.view.devices.items()}
        for device, commands_before in commands.items():
            try:
                answer = session_query(self.bus_settings, device, "status", session=session)
            except (QueryFailed, ValueError, RecursionError):
                answer = None
            if answer is not None and not isinstance(answer, dict):
                self.service.count("rejected")
                log.warning("rejected device=%s reason=session answer is not a map", device)
                answer = None
            with self.lock:
                track = self.view.devices.get(device)
                if track is None or not track.status_answered(json_ready(answer), commands_before):
                    continue
                version = answer.get("active_version") if answer else None
                if not isinstance(version, int) or isinstance(version, bool):
                    version = None
                stale = version is not None and version != track.calibration_version_seen
            if stale:
                self._refresh_calibration(device, version)

    def _refresh_calibration(self, device: str, version: int) -> None:
        session = self.service.session
        ns = self.service.namespace
        payload = fit_version(session, ns, device, version, QUERY_TIMEOUT_S) if session else None
        if payload is None:
            return
        record = messages.decode(payload, "calibration")
        with self.lock:
            track = self.view.devices[device]
            track.calibration = calibration_summary(record)
            track.calibration_version_seen = version
            self.view.changes += 1

    def run_session_command(self, device: str, action: str, params: dict[str, Any]) -> dict:
        """What `magstep calib start|stop|cancel --dev DEVICE` would do; its JSON answer."""
        answer = session_query(
            self.bus_settings, device, action, params, session=self.service.session
        )
        with self.lock:
            track = self.view.devices.get(device)
            if track is not None:
                track.command_answered(json_ready(answer))
                self.view.changes += 1
        self.service.count(f"session_{action}")
        return answer


class WebApp:
    """The aiohttp application over a live BusSide or a ReplayView."""

    def __init__(
        self, config: PageConfig, bus_side: BusSide | None, replay: ReplayView | None
    ) -> None:
        self.config = config
        self.bus = bus_side
        self.replay = replay
        self.clients: set[web.WebSocketResponse] = set()
        self.app = web.Application()
        self.app.add_routes(
            [
                web.get("/", self.index),
                web.get("/ws", self.websocket),
                web.get("/api/state", self.state),
                web.post("/api/calibration/{device}/{action}", self.calibration_action),
                web.static("/static", STATIC_DIR),
            ]
        )

    async def index(self, _request: web.Request) -> web.FileResponse:
        return web.FileResponse(STATIC_DIR / "index.html")

    def _frame(self, cursor: dict[str, int], services_seen: int | None) -> dict[str, Any]:
        assert self.bus is not None
        with self.bus.lock:
            return self.bus.view.frame(cursor, services_seen)

    async def state(self, _request: web.Request) -> web.Response:
        if self.replay is not None:
            frame = self.replay.frame_at(self.replay.end)
        else:
            frame = self._frame({}, None)
        return web.json_response(frame, dumps=strict_json)

    async def websocket(self, request: web.Request) -> web.WebSocketResponse:
        ws = web.WebSocketResponse(heartbeat=20.0, max_msg_size=64 * 1024)
        if len(self.clients) >= MAX_CLIENTS:
            raise web.HTTPServiceUnavailable(text=f"at most {MAX_CLIENTS} pages at once")
        await ws.prepare(request)
        self.clients.add(ws)
        try:
            await ws.send_json(self.config.hello(self.replay))
            if self.replay is not None:
                await self._serve_replay(ws)
            else:
                await self._serve_live(ws)
        finally:
            self.clients.discard(ws)
        return ws

    async def _serve_live(self, ws: web.WebSocketResponse) -> None:
        cursor: dict[str, int] = {}
        services_seen: int | None = None
        changes_seen = -1
        reader = asyncio.ensure_future(self._read_until_closed(ws))
        try:
            while not ws.closed and not reader.done():
                frame = self._frame(cursor, services_seen)
                services_seen = frame.get("services_version", services_seen)
                if frame["changes"] != changes_seen or "services" in frame:
                    changes_seen = frame["changes"]
                    await ws.send_str(strict_json(frame))
                await asyncio.sleep(1.0 / PUSH_HZ)
        except (ConnectionResetError, RuntimeError) as exc:
            log.info("page_disconnected reason=%s", exc)
        finally:
            reader.cancel()

    async def _read_until_closed(self, ws: web.WebSocketResponse) -> None:
        async for message in ws:
            if message.type == WSMsgType.ERROR:
                break

    async def _serve_replay(self, ws: web.WebSocketResponse) -> None:
        assert self.replay is not None
        await ws.send_json(self.replay.frame_at(self.replay.end))
        async for message in ws:
            if message.type != WSMsgType.TEXT:
                continue
            try:
                request = json.loads(message.data)
                t = float(request["t"]) if request.get("type") == "seek" else None
            except (ValueError, TypeError, KeyError, AttributeError):
                await ws.send_json({"type": "error", "error": "expected {type: seek, t: seconds}"})
                continue
            if t is not None:
                await ws.send_json(self.replay.frame_at(t))

    async def calibration_action(self, request: web.Request) -> web.Response:
        device, action = request.match_info["device"], request.match_info["action"]
        if self.bus is None:
            return _refuse(405, "a replay is read-only")
        operator = self.config.credentials.operator(request.headers.get("Authorization"))
        if operator is None:
            log.warning(
                "operator_refused device=%s action=%s peer=%s", device, action, request.remote
            )
            self.bus.service.count("operator_refused")
            why = (
                "operator credential required"
                if self.config.credentials.configured
                else "this page is read-only (no operator credential is configured)"
            )
            return _refuse(401, why)
        if action not in SESSION_ACTIONS:
            return _refuse(404, f"unknown action {action!r}; one of {', '.join(SESSION_ACTIONS)}")
        try:
            keys.validate_name(device, "device name")
            body = await request.json() if request.can_read_body else {}
            if not isinstance(body, dict):
                raise ValueError("the request body must be a JSON object")
            params = session_params(body)
        except (ValueError, keys.KeyNameError) as exc:
            return _refuse(400, str(exc))
        log.info("operator_action operator=%s device=%s action=%s", operator, device, action)
        loop = asyncio.get_running_loop()
        try:
            answer = await loop.run_in_executor(
                None, self.bus.run_session_command, device, action, params
            )
        except (QueryFailed, ValueError) as exc:
            return _refuse(502, str(exc))
        return web.json_response(answer)


def session_params(body: dict[str, Any]) -> dict[str, Any]:
    """The SESSION_PARAMS of a request body (null or "" left out); ValueError naming one that is
    not a finite number or a plain word of at most MAX_PARAM_CHARS (a ``;`` or ``=`` in it would
    add parameters of its own to the session query)."""
    params = {}
    for name in SESSION_PARAMS:
        value = body.get(name)
        if value is None or value == "":
            continue
        if isinstance(value, bool) or not isinstance(value, (int, float, str)):
            raise ValueError(f"{name} must be a number or a word, got {type(value).__name__}")
        if isinstance(value, float) and not math.isfinite(value):
            raise ValueError(f"{name} must be a finite number, got {value}")
        if isinstance(value, str) and (
            len(value) > MAX_PARAM_CHARS or not set(value).isdisjoint(SELECTOR_CHARS)
        ):
            raise ValueError(
                f"{name} must be at most {MAX_PARAM_CHARS} characters without any of "
                f"{' '.join(sorted(SELECTOR_CHARS))}"
            )
        params[name] = value
    return params


def listed_devices(details: Any) -> list[str]:
    """The device names a calibration service's status details list: the keys of its
    ``active_versions`` map and its ``sessions`` (a map or a list); anything else there (a
    number, nested values that are not names) lists none."""
    if not isinstance(details, dict):
        return []
    names: list[str] = []
    for listed in (details.get("active_versions"), details.get("sessions")):
        if isinstance(listed, (dict, list)):
            names += [name for name in listed if isinstance(name, str) and name]
    return names


def _refuse(status: int, reason: str) -> web.Response:
    return web.json_response({"error": reason}, status=status)


def _json_default(value: Any) -> Any:
    if hasattr(value, "tolist"):
        return value.tolist()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def strict_json(value: Any) -> str:
    """JSON a browser's JSON.parse takes (no NaN or Infinity; arrays as lists)."""
    return json.dumps(value, allow_nan=False, default=_json_default)


async def serve(app: WebApp, host: str, port: int, stopping: threading.Event) -> None:
    """Serve ``app`` on host:port until ``stopping`` is set."""
    runner = web.AppRunner(app.app, access_log=None)
    await runner.setup()
    site = web.TCPSite(runner, host, port)
    await site.start()
    log.info("serving url=http://%s:%d/ mode=%s", host, port, app.config.mode)
    print(f"magstep web on http://{host}:{port}/ ({app.config.mode})", flush=True)
    try:
        while not stopping.is_set():
            await asyncio.sleep(0.2)
    finally:
        for ws in list(app.clients):
            await ws.close()
        await runner.cleanup()

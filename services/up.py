"""`magstep router` (the loopback rendezvous, or a site's router) and `magstep up` (everything).

``magstep up`` is itself the router: it listens on the rendezvous endpoint, starts acquisition,
calibration, navigation and the recorder as separate processes connected to it, restarts any that
dies (with backoff), and stops them all on SIGINT or SIGTERM.
"""

from __future__ import annotations

import argparse
import ctypes
import fcntl
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass

from common import bus
from services.acquisition.emulator import Faults
from services.acquisition.service import MAX_EMULATED_DEVICES
from services.arguments import add_bus_arguments, add_limit_arguments, bus_settings
from services.calibration.arguments import add_in_use_arguments, in_use_flags
from services.runtime import Service
from services.status import watch_presence

RESTART_BACKOFF_S = (1.0, 2.0, 5.0, 10.0, 30.0)
STABLE_RUN_S = 60.0
"""A child that ran this long before it exited starts again from the first back-off step."""
PR_SET_PDEATHSIG = 1


class AlreadyUp(RuntimeError):
    """Another `magstep up` holds the namespace's lock; the message names it."""


def lock_path(namespace: str, endpoint: str) -> str:
    """The lock file of `magstep up` for a namespace on a rendezvous endpoint, in the user's
    runtime folder."""
    folder = os.environ.get("XDG_RUNTIME_DIR") or tempfile.gettempdir()
    where = "".join(c if c.isalnum() else "-" for c in endpoint)
    return os.path.join(folder, f"magstep-up-{namespace}-{where}.lock")


def acquire_up_lock(namespace: str, endpoint: str, log_dir: str) -> int:
    """Hold the namespace's lock for the life of this process (the kernel drops it when the
    process dies, however it dies); AlreadyUp naming the holder otherwise. Returns the fd."""
    path = lock_path(namespace, endpoint)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = os.pread(fd, 4096, 0).decode(errors="replace").strip() or "unknown"
        os.close(fd)
        raise AlreadyUp(
            f"magstep up is already running for namespace {namespace!r} on {endpoint} "
            f"({holder}); "
            f"stop it first (lock {path})"
        ) from None
    started = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"pid {os.getpid()}, started {started}, logs in {log_dir}\n".encode(), 0)
    return fd


def _load_prctl() -> Callable[..., int] | None:
    try:
        return ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None


_PRCTL = _load_prctl()


def _die_with_parent() -> None:
    """In the child before exec: SIGTERM when `magstep up` dies, even by SIGKILL (Linux's
    PR_SET_PDEATHSIG; prctl is looked up before forking, so the child only calls it)."""
    if _PRCTL is not None:
        _PRCTL(PR_SET_PDEATHSIG, int(signal.SIGTERM))


def run_router(args: argparse.Namespace) -> int:
    """A zenoh router inside a magstep service (liveliness and status like any other)."""
    runtime = bus.prepare_router_runtime()
    conf = bus.make_config(
        mode=args.mode or "router",
        listen=args.listen,
        connect=args.connect,
        config_file=args.zenoh_config,
    )
    service = Service("router", bus_settings(args), config=conf, instance=args.instance)
    service.start(announce=False, status=False)
    try:
        watch_presence(service)
        service.announce()
        service.log.info(
            "routing listen=%s zenoh_runtime=%s", conf.get_json("listen/endpoints"), runtime
        )
        service.wait()
    finally:
        service.close()
    return 0


@dataclass
class Child:
    """One supervised service process."""

    name: str
    argv: list[str]
    process: subprocess.Popen | None = None
    restarts: int = 0
    failures: int = 0
    next_start: float = 0.0
    started_at: float = 0.0
    log_path: str | None = None


def child_commands(args: argparse.Namespace, endpoint: str) -> list[tuple[str, list[str]]]:
    """The magstep sub-commands `up` runs, each connected to ``endpoint``."""
    common = ["--namespace", args.namespace, "--connect", endpoint]
    limits = ["--max-devices", str(args.max_devices), "--device-idle-s", str(args.device_idle_s)]
    acquire = ["acquire", "--device", args.device or "emulate", *common]
    if args.name:
        acquire += ["--name", args.name]
    if args.inertial_rate:
        acquire += ["--inertial-rate", str(args.inertial_rate)]
    if args.device is None:
        acquire += ["--devices", str(args.devices)]
        if args.emulate_faults:
            acquire += ["--emulate-faults", args.emulate_faults]
    commands = [
        ("acquisition", acquire),
        (
            "calibration",
            ["calib", "serve", "--store", args.store, *common, *limits, *in_use_flags(args)],
        ),  # fmt: skip
    ]
    for index in range(args.navigators):
        name = "navigation" if args.navigators == 1 else f"navigation-{index + 1}"
        commands.append((name, ["navigate", "serve", *common, *limits]))
    if not args.no_record:
        commands.append(("recorder", ["record", "--out", args.record_dir, *common]))
    return commands


def _start(child: Child, log_dir: str) -> None:
    """Start a child: its log rotates (``--log-file``), its own output goes to ``NAME.out``,
    and it dies with this process."""
    log_path = os.path.join(log_dir, f"{child.name}.log")
    child.log_path = log_path
    argv = ["--log-file", log_path, *child.argv]
    with open(os.path.join(log_dir, f"{child.name}.out"), "ab") as output:
        child.process = subprocess.Popen(
            [sys.executable, "-m", "services.cli", *argv],
            stdout=output,
            stderr=subprocess.STDOUT,
            start_new_session=True,
            preexec_fn=_die_with_parent,
        )
    child.started_at = time.monotonic()


def restart_delay(child: Child, now: float) -> float:
    """The back-off before restarting ``child``: longer after each quick failure, back to the
    first step after a run of STABLE_RUN_S or more."""
    if now - child.started_at >= STABLE_RUN_S:
        child.failures = 0
    delay = RESTART_BACKOFF_S[min(child.failures, len(RESTART_BACKOFF_S) - 1)]
    child.failures += 1
    return delay


def _stop_all(children: list[Child], service: Service, grace_s: float = 10.0) -> None:
    for child in children:
        if child.process and child.process.poll() is None:
            os.killpg(child.process.pid, signal.SIGTERM)
    deadline = time.monotonic() + grace_s
    for child in children:
        if not child.process:
            continue
        try:
            child.process.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            service.log.warning("kill child=%s after %.0f s", child.name, grace_s)
            os.killpg(child.process.pid, signal.SIGKILL)
            child.process.wait()


def run_up(args: argparse.Namespace) -> int:
    """Router plus every service, supervised until SIGINT or SIGTERM."""
    bus.prepare_router_runtime()
    listen = args.listen or [bus.DEFAULT_RENDEZVOUS]
    conf = bus.make_config(mode="router", listen=listen, connect=[], config_file=args.zenoh_config)
    os.makedirs(args.log_dir, exist_ok=True)
    os.makedirs(args.record_dir, exist_ok=True)
    try:
        lock = acquire_up_lock(args.namespace, listen[0], args.log_dir)
    except AlreadyUp as exc:
        print(f"magstep up: {exc}", file=sys.stderr)
        return 1
    endpoint = listen[0].replace("0.0.0.0", "127.0.0.1")
    service = Service("up", bus_settings(args), config=conf, instance=args.instance)
    children = [Child(name, argv) for name, argv in child_commands(args, endpoint)]
    service.add_details(
        lambda: {
            c.name: {"pid": c.process.pid if c.process else None, "restarts": c.restarts}
            for c in children
        }
    )
    try:
        service.start()
    except Exception as exc:
        os.close(lock)
        print(
            f"magstep up: cannot listen on {listen} ({exc}); is another router running?",
            file=sys.stderr,
        )
        return 1
    try:
        for child in children:
            _start(child, args.log_dir)
            service.log.info(
                "started child=%s pid=%d log=%s", child.name, child.process.pid, child.log_path
            )
        print(
            f"magstep is up on {endpoint}: {', '.join(c.name for c in children)}; "
            f"logs in {args.log_dir}; `magstep status` and `magstep pose --follow` to look, "
            "Ctrl-C to stop",
            flush=True,
        )
        while not service.wait(0.5):
            now = time.monotonic()
            for child in children:
                if child.process is None:
                    if now >= child.next_start:
                        _start(child, args.log_dir)
                        service.log.info("restarted child=%s pid=%d", child.name, child.process.pid)
                    continue
                code = child.process.poll()
                if code is None:
                    continue
                delay = restart_delay(child, now)
                child.restarts += 1
                service.count("restarts")
                service.log.warning(
                    "child_exited child=%s code=%s restart_in_s=%.0f log=%s",
                    child.name,
                    code,
                    delay,
                    child.log_path,
                )
                child.process = None
                child.next_start = now + delay
    finally:
        _stop_all(children, service)
        service.close()
        os.close(lock)
    return 0


def _bounded_count(what: str, most: int) -> Callable[[str], int]:
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{what} must be a whole number, not {text!r}"
            ) from None
        if not 1 <= value <= most:
            raise argparse.ArgumentTypeError(f"{what} must be 1 to {most}, not {value}")
        return value

    return parse


_device_count = _bounded_count("--devices", MAX_EMULATED_DEVICES)
_navigator_count = _bounded_count("--navigators", 16)


def _fault_spec(spec: str) -> str:
    try:
        Faults.parse(spec)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return spec


def register(commands: argparse._SubParsersAction, reports: argparse._SubParsersAction) -> None:
    """`magstep router` and `magstep up`."""
    p = commands.add_parser("router", help="run a zenoh router (default on tcp/127.0.0.1:7447)")
    add_bus_arguments(p)
    p.add_argument("--instance", default=None, help="instance name (default HOST-PID)")
    p.set_defaults(func=run_router)

    p = commands.add_parser("up", help="start the whole system (emulated MTi without --device)")
    add_bus_arguments(p)
    p.add_argument("--instance", default=None, help="instance name (default HOST-PID)")
    p.add_argument(
        "--device",
        default=None,
        help="serial:///dev/ttyUSB0, a pyserial URL, replay:FILE (default: emulate)",
    )
    p.add_argument("--name", default=None, help="device name (default: its DeviceID)")
    p.add_argument(
        "--devices", type=_device_count, default=1, metavar="N",
        help="without --device: N emulated MTis, each walking its own scenario",
    )  # fmt: skip
    p.add_argument(
        "--emulate-faults", type=_fault_spec, default=None, metavar="SPEC",
        help="without --device: the emulators' fault injection, e.g. "
        "drop=0.001,corrupt=0.001,pause_every=20,pause_s=0.5,unplug_every=30,unplug_s=2",
    )  # fmt: skip
    p.add_argument(
        "--inertial-rate", type=int, default=None, metavar="HZ",
        help="acceleration and rate of turn rate (<= 400 Hz; default the magnetometer's 100 Hz)",
    )  # fmt: skip
    p.add_argument(
        "--navigators", type=_navigator_count, default=1, metavar="K",
        help="navigation instances sharing the devices (each device navigated by one)",
    )  # fmt: skip
    p.add_argument(
        "--store", default="magstep-data/calibration.sqlite", help="calibration store (SQLite)"
    )
    p.add_argument("--record-dir", default="magstep-data/recordings", help="MCAP folder")
    p.add_argument("--no-record", action="store_true", help="do not run the recorder")
    p.add_argument("--log-dir", default="magstep-data/logs", help="one log file per service")
    add_limit_arguments(p)
    add_in_use_arguments(p)
    p.set_defaults(func=run_up)

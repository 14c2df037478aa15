"""The deploy/ files on this machine: zenoh configs localised to loopback ports, `magstep status`
with a config, and groups of processes (services, taps, deploy scripts) stopped at a test's end."""

from __future__ import annotations

import itertools
import json
import os
import pathlib
import signal
import subprocess
import time
from collections.abc import Sequence

import zenoh
from conftest import PROJECT_ROOT, magstep_command

ZENOH_DIR = PROJECT_ROOT / "deploy" / "zenoh"
SCRIPTS = PROJECT_ROOT / "deploy" / "multi-host"

_copies = itertools.count()

# What a deployment edits, and what a test on this machine puts instead.
PLACEHOLDERS = {
    "router.site.example:7447": "127.0.0.1:{port}",
    "0.0.0.0:7447": "127.0.0.1:{port}",
    "127.0.0.1:7447": "127.0.0.1:{port}",
    "tcp/0.0.0.0:0": "tcp/127.0.0.1:0",
}


def localise(
    name: str,
    out_dir: pathlib.Path,
    port: int,
    certs: pathlib.Path | None = None,
    users: pathlib.Path | None = None,
    replace: dict[str, str] | None = None,
) -> pathlib.Path:
    """A copy of deploy/zenoh/NAME with the router on 127.0.0.1:PORT and the given cert and user
    files; fails if anything that points off this machine or into /etc is left."""
    text = (ZENOH_DIR / name).read_text()
    for placeholder, local in PLACEHOLDERS.items():
        text = text.replace(placeholder, local.format(port=port))
    if certs is not None:
        text = text.replace("/etc/magstep/certs", str(certs))
    if users is not None:
        text = text.replace("/etc/magstep/users.txt", str(users))
    for old, new in (replace or {}).items():
        assert old in text, f"{name} no longer contains {old!r}"
        text = text.replace(old, new)
    body = "\n".join(line.split("//")[0] for line in text.splitlines())
    for left in ("router.site.example", "0.0.0.0", "/etc/magstep"):
        assert left not in body, f"{name}: {left} left after localising"
    out = out_dir / f"{pathlib.Path(name).stem}-{port}-{next(_copies)}.json5"
    out.write_text(text)
    return out


def run_status(
    config: pathlib.Path, *extra: str, prefix: Sequence[str] = ()
) -> subprocess.CompletedProcess:
    """`magstep status --config CONFIG --json EXTRA` under ``prefix`` (e.g. `ip netns exec NS`)."""
    return subprocess.run(
        [*prefix, *magstep_command("status", "--config", str(config), "--json", *extra)],
        cwd=PROJECT_ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )


def services_listed(config: pathlib.Path, prefix: Sequence[str] = ()) -> set[str]:
    """Names of the services `magstep status` lists with CONFIG (those up or not answering, not
    those it names unreachable); empty when it cannot connect."""
    out = run_status(config, prefix=prefix)
    return {e["service"] for e in json.loads(out.stdout)} if out.returncode == 0 else set()


def json_lines(path: pathlib.Path) -> list[dict]:
    """The JSON objects a tap wrote, one a line."""
    return [json.loads(x) for x in path.read_text().splitlines() if x.strip()]


class ProcessGroup:
    """Processes started by a test, each in its own process group with its stdout in LABEL.out and
    stderr in LABEL.log under ``tmp_path``; :meth:`stop` ends them, the last started first."""

    def __init__(self, tmp_path: pathlib.Path, grace_s: float) -> None:
        self.tmp_path = tmp_path
        self.grace_s = grace_s
        self.procs: list[subprocess.Popen] = []

    def start(
        self, label: str, argv: list[str], env: dict[str, str] | None = None
    ) -> tuple[subprocess.Popen, pathlib.Path]:
        """Start ``argv`` with MAGSTEP set to this checkout's command; returns it and its stdout."""
        out = self.tmp_path / f"{label}.out"
        with open(out, "wb") as stdout, open(self.tmp_path / f"{label}.log", "wb") as stderr:
            proc = subprocess.Popen(
                argv,
                cwd=PROJECT_ROOT,
                stdout=stdout,
                stderr=stderr,
                env={**os.environ, "MAGSTEP": " ".join(magstep_command()), **(env or {})},
                start_new_session=True,
            )
        self.procs.append(proc)
        return proc, out

    def magstep(self, label: str, *args: str) -> subprocess.Popen:
        """Start `magstep ARGS`."""
        return self.start(label, magstep_command(*args))[0]

    def log(self, label: str) -> str:
        """What LABEL wrote on stderr so far."""
        path = self.tmp_path / f"{label}.log"
        return path.read_text() if path.exists() else ""

    def stop(self) -> None:
        """SIGTERM each process group still running; SIGKILL it after ``grace_s``, and SIGKILL
        what is left of every group (a script's child that outlived it) at the end."""
        for proc in reversed(self.procs):
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)
                try:
                    proc.wait(self.grace_s)
                except subprocess.TimeoutExpired:
                    os.killpg(proc.pid, signal.SIGKILL)
                    proc.wait(10)
        for proc in self.procs:
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass


# --- a site from deploy/certs/make-site.sh -------------------------------------------------------

MAKE_SITE = PROJECT_ROOT / "deploy" / "certs" / "make-site.sh"
DEVICE = "d1"
IDENTITIES = (
    f"acquisition-{DEVICE}",
    "calibration",
    "navigation",
    "recorder",
    "operator",
    "reader",
)


def make_site(out: pathlib.Path, router_name: str, port: int) -> pathlib.Path:
    """`make-site.sh OUT ROUTER_NAME d1` with the configs naming OUT instead of /etc/magstep;
    returns OUT/zenoh, which holds router.json5 and one config per identity."""
    subprocess.run(
        ["sh", str(MAKE_SITE), str(out), router_name, DEVICE],
        env={**os.environ, "ETC": str(out), "PORT": str(port)},
        check=True, capture_output=True, timeout=60,
    )  # fmt: skip
    return out / "zenoh"


# Every rule of router-site.json5, each with what it must allow and what it must deny:
# (identity, action, key, allowed). Actions: put (seen by the reader's subscriber on magstep/**),
# serve (a queryable, asked by an identity that may ask), alive (a liveliness token, listed by the
# reader), ask (a query to a queryable that is allowed).
ACL_MATRIX = (
    ("acquisition-d1", "put", "magstep/dev/d1/imu", True),
    ("acquisition-d1", "put", "magstep/dev/d1/mag/raw", True),
    ("acquisition-d1", "put", "magstep/dev/d2/imu", False),
    ("acquisition-d1", "put", "magstep/dev/d1/pose", False),
    ("acquisition-d1", "put", "magstep/dev/d1/mag/corrected", False),
    ("acquisition-d1", "put", "elsewhere/dev/d1/imu", False),
    ("calibration", "put", "magstep/dev/d1/mag/corrected", True),
    ("calibration", "put", "magstep/dev/d1/calibration", True),
    ("calibration", "put", "magstep/dev/d1/mag/raw", False),
    ("navigation", "put", "magstep/dev/d1/calibration", False),
    ("navigation", "put", "magstep/dev/d1/pose", True),
    ("navigation", "put", "magstep/dev/d1/imu", False),
    ("recorder", "put", "magstep/dev/d1/imu", False),
    ("operator", "put", "magstep/dev/d1/pose", False),
    ("reader", "put", "magstep/dev/d1/pose", False),
    ("acquisition-d1", "serve", "magstep/dev/d1/imu/backfill", True),
    ("acquisition-d1", "serve", "magstep/dev/d1/mag/raw/backfill", True),
    ("acquisition-d1", "serve", "magstep/dev/d2/imu/backfill", False),
    ("acquisition-d1", "serve", "magstep/status/acquisition/p", True),
    ("acquisition-d1", "serve", "magstep/status/navigation/forged-by-acquisition", False),
    ("calibration", "serve", "magstep/dev/d1/calibration", True),
    ("calibration", "serve", "magstep/dev/d1/calibration/session", True),
    ("calibration", "serve", "magstep/dev/d1/mag/corrected/backfill", True),
    ("calibration", "serve", "magstep/status/calibration/p", True),
    ("calibration", "serve", "magstep/dev/d1/imu/backfill", False),
    ("navigation", "serve", "magstep/status/navigation/p", True),
    ("navigation", "serve", "magstep/dev/d3/calibration", False),
    ("recorder", "serve", "magstep/status/recorder/p", True),
    ("recorder", "serve", "magstep/status/calibration/forged-by-recorder", False),
    ("reader", "serve", "magstep/status/navigation/forged-by-reader", False),
    ("reader", "serve", "magstep/dev/d4/calibration/session", False),
    ("operator", "serve", "magstep/status/operator/p", False),
    ("acquisition-d1", "alive", "magstep/alive/acquisition/p", True),
    ("acquisition-d1", "alive", "magstep/alive/navigation/forged-by-acquisition", False),
    ("calibration", "alive", "magstep/alive/calibration/p", True),
    ("navigation", "alive", "magstep/alive/navigation/p", True),
    ("navigation", "alive", "magstep/alive/calibration/forged-by-navigation", False),
    ("recorder", "alive", "magstep/alive/recorder/p", True),
    ("reader", "alive", "magstep/alive/navigation/forged-by-reader", False),
    ("operator", "alive", "magstep/alive/operator/p", False),
    ("acquisition-d1", "alive", "magstep/dev/d1/imu", True),
    ("acquisition-d1", "alive", "magstep/dev/d2/imu", False),
    ("navigation", "alive", "magstep/dev/d3/imu", False),
    ("reader", "alive", "magstep/dev/d4/imu", False),
    ("operator", "ask", "magstep/dev/d1/calibration/session", True),
    ("reader", "ask", "magstep/dev/d1/calibration/session", False),
    ("navigation", "ask", "magstep/dev/d1/calibration/session", False),
    ("reader", "ask", "magstep/dev/d1/calibration", True),
    ("reader", "ask", "magstep/status/calibration/p", True),
    ("reader", "ask", "magstep/**", False),
    ("reader", "ask", "magstep/dev/d1/calibration/**", False),
    ("recorder", "ask", "magstep/dev/d1/imu/backfill", True),
    ("reader", "ask", "magstep/dev/d1/mag/corrected/backfill", True),
)
# Who asks a queryable under test: an identity the rules let ask that key.
ASKER = (
    ("magstep/dev/*/calibration/session", "operator"),
    ("magstep/dev/*/*/backfill", "recorder"),
    ("magstep/dev/*/*/*/backfill", "recorder"),
    ("magstep/**", "watch"),
)


NO_CONSOLIDATION = zenoh.ConsolidationMode.NONE


def _asker_of(key: str) -> str:
    return next(who for expr, who in ASKER if zenoh.KeyExpr(expr).includes(zenoh.KeyExpr(key)))


def acl_matrix(config_dir: pathlib.Path, settle_s: float = 1.5) -> list[dict]:
    """Run ACL_MATRIX against the router of ``config_dir`` (one session per identity, opened with
    its config): one result per row, ``allowed`` as expected and ``seen`` as it happened."""
    # "watch" is a second reader session, which observes and asks: a session's own puts, tokens
    # and queryables reach its own subscribers and queries without passing the router.
    sessions = {
        who: zenoh.open(zenoh.Config.from_file(str(config_dir / f"{who}.json5")))
        for who in IDENTITIES
    }
    sessions["watch"] = zenoh.open(zenoh.Config.from_file(str(config_dir / "reader.json5")))
    kept: list = []
    try:
        seen_puts: set[tuple[str, str]] = set()
        watch = sessions["watch"]
        kept.append(
            watch.declare_subscriber(
                "**",
                lambda s: seen_puts.add(
                    (str(s.key_expr), s.payload.to_bytes().decode(errors="replace"))
                ),
            )
        )
        kept.append(watch.declare_subscriber("magstep/**", lambda s: None))
        for who, action, key, _ in ACL_MATRIX:
            session = sessions[who]
            if action == "serve":
                kept.append(
                    session.declare_queryable(key, lambda q, w=who: q.reply(q.key_expr, w.encode()))
                )
            elif action == "alive":
                kept.append(session.liveliness().declare_token(key))
        time.sleep(settle_s)
        publishers = {}
        for who, action, key, _ in ACL_MATRIX:
            if action == "put":
                publishers[(who, key)] = sessions[who].declare_publisher(key)
        time.sleep(settle_s)
        for (who, _key), publisher in publishers.items():
            publisher.put(who.encode())
        pending = {}
        for who, action, key, _ in ACL_MATRIX:
            if action == "serve":
                pending[(who, action, key)] = sessions[_asker_of(key)].get(
                    key, timeout=settle_s * 2, consolidation=NO_CONSOLIDATION
                )
            elif action == "ask":
                asker = sessions["watch" if who == "reader" else who]
                pending[(who, action, key)] = asker.get(
                    key, timeout=settle_s * 2, consolidation=NO_CONSOLIDATION
                )
        answered = {
            k: [r.ok.payload.to_bytes().decode(errors="replace") for r in replies if r.ok]
            for k, replies in pending.items()
        }
        alive = {
            str(r.ok.key_expr)
            for r in watch.liveliness().get("magstep/**", timeout=settle_s * 2)
            if r.ok is not None
        }
        time.sleep(settle_s)
        results = []
        for who, action, key, allowed in ACL_MATRIX:
            if action == "put":
                seen = (key, who) in seen_puts
            elif action == "alive":
                seen = key in alive
            elif action == "serve":
                seen = who in answered[(who, action, key)]
            else:
                seen = bool(answered[(who, action, key)])
            results.append(
                {"identity": who, "action": action, "key": key, "allowed": allowed, "seen": seen}
            )
        return results
    finally:
        for entity in kept:
            try:
                entity.undeclare()
            except Exception:
                pass
        for session in sessions.values():
            session.close()


# --- arrival probe: `python tests/deployment.py probe CONFIG OUT KEY...` --------------------------


def probe(config: str, out: str, key_exprs: Sequence[str]) -> None:
    """Subscribe to KEY... with CONFIG and append ``wall_time key`` to OUT for every sample (and
    ``wall_time put:KEY`` / ``delete:KEY`` for liveliness tokens coming and going), until SIGTERM;
    what a host sees of each stream and of the services' presence, and when."""
    arrivals: list[tuple[float, str]] = []
    stop = False

    def on_term(*_: object) -> None:
        nonlocal stop
        stop = True

    signal.signal(signal.SIGTERM, on_term)
    with zenoh.open(zenoh.Config.from_file(config)) as session, open(out, "a") as sink:
        subscribers = [
            session.declare_subscriber(k, lambda s: arrivals.append((time.time(), str(s.key_expr))))
            for k in key_exprs
        ]
        subscribers.append(
            session.liveliness().declare_subscriber(
                "magstep/alive/**",
                lambda s: arrivals.append(
                    (time.time(), f"{str(s.kind).rsplit('.', 1)[-1].lower()}:{s.key_expr}")
                ),
            )
        )
        while not stop:
            time.sleep(0.1)
            taken, arrivals[:] = arrivals[:], []
            sink.writelines(f"{t:.4f} {k}\n" for t, k in taken)
            sink.flush()
        for subscriber in subscribers:
            subscriber.undeclare()


def arrivals(path: pathlib.Path) -> dict[str, list[float]]:
    """What a probe wrote: arrival times per key."""
    found: dict[str, list[float]] = {}
    for line in path.read_text().splitlines():
        t, _, key = line.partition(" ")
        found.setdefault(key, []).append(float(t))
    return found


def longest_gap(times: Sequence[float], start: float, end: float) -> float:
    """The longest time without an arrival between ``start`` and ``end`` (the window's edges count,
    so a stream that stops shows the whole rest of the window)."""
    inside = [start, *(t for t in times if start < t < end), end]
    return max(b - a for a, b in zip(inside, inside[1:], strict=False))


if __name__ == "__main__":
    import sys

    if len(sys.argv) >= 5 and sys.argv[1] == "probe":
        probe(sys.argv[2], sys.argv[3], sys.argv[4:])
    else:
        sys.exit("usage: deployment.py probe CONFIG OUT KEY...")

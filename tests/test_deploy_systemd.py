"""deploy/systemd: the units parse, start the magstep console script with flags that `magstep`
accepts, and pass `systemd-analyze verify` where it is installed."""

from __future__ import annotations

import configparser
import pathlib
import re
import shlex
import shutil
import subprocess
import tomllib

import pytest
from conftest import PROJECT_ROOT, missing_here

from services.cli import build_parser

SYSTEMD_DIR = PROJECT_ROOT / "deploy" / "systemd"
UNITS = ["magstep-router.service", "magstep@.service"]
ENV_EXAMPLES = sorted(p.name for p in SYSTEMD_DIR.glob("*.env.example"))
INSTALLED_SCRIPT = "/opt/magstep/.venv/bin/magstep"


def read_unit(name: str) -> configparser.ConfigParser:
    unit = configparser.ConfigParser(strict=True, interpolation=None, delimiters=("=",))
    unit.optionxform = str
    unit.read_string((SYSTEMD_DIR / name).read_text())
    return unit


def read_env(name: str) -> dict[str, str]:
    env = {}
    for line in (SYSTEMD_DIR / name).read_text().splitlines():
        if line.strip() and not line.lstrip().startswith("#"):
            key, sep, value = line.partition("=")
            assert sep, f"{name}: not KEY=value: {line!r}"
            env[key.strip()] = value.strip()
    return env


def expand(exec_start: str, env: dict[str, str], instance: str) -> list[str]:
    """ExecStart as systemd expands it: ${VAR} one word, $VAR split on white space, %i, %H (in the
    Environment= values too)."""
    env = {k: v.replace("%i", instance) for k, v in env.items()}
    words: list[str] = []
    for word in shlex.split(exec_start.replace("%i", instance).replace("%H", "host")):
        if re.fullmatch(r"\$\{\w+\}", word):
            words.append(env[word[2:-1]])
        elif re.fullmatch(r"\$\w+", word):
            words.extend(env.get(word[1:], "").split())
        else:
            words.append(word)
    return words


def test_console_script_is_magstep():
    project = tomllib.loads((PROJECT_ROOT / "pyproject.toml").read_text())
    assert project["project"]["scripts"]["magstep"] == "services.cli:main"


@pytest.mark.parametrize("name", UNITS)
def test_units_parse_and_start_the_magstep_console_script(name):
    unit = read_unit(name)
    assert {"Unit", "Service", "Install"} <= set(unit.sections())
    service = unit["Service"]
    argv = shlex.split(service["ExecStart"])
    assert argv[0] == INSTALLED_SCRIPT
    assert "--config" in argv
    assert service["KillSignal"] == "SIGTERM"
    assert service["Restart"] == "on-failure"
    assert unit["Install"]["WantedBy"] == "multi-user.target"
    assert "network-online.target" in unit["Unit"]["After"]


def test_router_unit_runs_magstep_router_with_the_router_config():
    unit = read_unit("magstep-router.service")
    env = dict(e.split("=", 1) for e in unit["Service"]["Environment"].split())
    argv = expand(unit["Service"]["ExecStart"], env, "")
    args = build_parser().parse_args(argv[1:])
    assert args.command == "router"
    assert args.zenoh_config == "/etc/magstep/zenoh/router.json5"
    assert unit["Service"]["EnvironmentFile"] == "-/etc/magstep/router.env"


def test_template_takes_its_flags_from_the_instance_environment_file():
    unit = read_unit("magstep@.service")
    assert unit["Service"]["EnvironmentFile"] == "/etc/magstep/%i.env"
    assert "$MAGSTEP_COMMAND" in unit["Service"]["ExecStart"]
    assert unit["Service"]["StateDirectory"] == "magstep/%i"


@pytest.mark.parametrize("name", ENV_EXAMPLES)
def test_each_environment_example_gives_a_command_line_magstep_accepts(name):
    env = read_env(name)
    instance = name.removesuffix(".env.example")
    unit_name = "magstep-router.service" if instance == "router" else "magstep@.service"
    unit = read_unit(unit_name)
    defaults = dict(e.split("=", 1) for e in unit["Service"]["Environment"].split())
    argv = expand(unit["Service"]["ExecStart"], {**defaults, **env}, instance)
    args = build_parser().parse_args(argv[1:])
    assert args.zenoh_config == f"/etc/magstep/zenoh/{instance}.json5"
    if instance != "router":
        assert args.instance == f"host-{instance}"


def test_each_service_instance_runs_under_the_identity_of_its_own_config():
    """One config per instance, named as make-site.sh names the identities it writes."""
    unit = read_unit("magstep@.service")
    defaults = dict(e.split("=", 1) for e in unit["Service"]["Environment"].split())
    assert defaults["MAGSTEP_ZENOH_CONFIG"] == "/etc/magstep/zenoh/%i.json5"
    script = (PROJECT_ROOT / "deploy" / "certs" / "make-site.sh").read_text()
    identities = re.search(r'identities="([^"]+)"', script).group(1).replace("$device", "left-foot")
    instances = {n.removesuffix(".env.example") for n in ENV_EXAMPLES} - {"router"}
    assert instances <= set(identities.split())
    assert '>"$out/zenoh/$identity.json5"' in script, "make-site.sh names configs otherwise"
    for instance in instances:
        config = expand("${MAGSTEP_ZENOH_CONFIG}", defaults, instance)[0]
        assert config == f"/etc/magstep/zenoh/{instance}.json5", (instance, config)


def test_every_instance_named_in_the_template_has_an_environment_example():
    text = (SYSTEMD_DIR / "magstep@.service").read_text()
    named = set(re.findall(r"magstep@([\w-]+)\b", text))
    assert {"acquisition-left-foot", "calibration", "navigation", "recorder"} <= named
    assert {f"{n}.env.example" for n in named - {"acquisition-right-foot"}} <= set(ENV_EXAMPLES)


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_systemd_analyze_verify_accepts_the_units(tmp_path):
    """Verified with the script path pointing at this checkout's console script, which
    `systemd-analyze verify` requires to exist; any complaint about a unit fails the test."""
    local_script = pathlib.Path(PROJECT_ROOT / ".venv" / "bin" / "magstep")
    if not local_script.exists():
        missing_here(f"no console script at {local_script} (run make install)")
    for name in UNITS:
        text = (SYSTEMD_DIR / name).read_text().replace(INSTALLED_SCRIPT, str(local_script))
        (tmp_path / name).write_text(text)
    shutil.copy(tmp_path / "magstep@.service", tmp_path / "magstep@acquisition-left-foot.service")
    out = subprocess.run(
        [
            "systemd-analyze",
            "verify",
            "--man=no",
            str(tmp_path / "magstep-router.service"),
            str(tmp_path / "magstep@acquisition-left-foot.service"),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    complaints = [
        line
        for line in (out.stdout + out.stderr).splitlines()
        if str(tmp_path) in line or "magstep" in line
    ]
    assert out.returncode == 0 and not complaints, out.stdout + out.stderr


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_systemd_analyze_verify_catches_a_broken_unit(tmp_path):
    """The check above can fail: the unit as shipped names a script this machine lacks."""
    if pathlib.Path(INSTALLED_SCRIPT).exists():
        pytest.skip(f"{INSTALLED_SCRIPT} is installed here")
    broken = tmp_path / "magstep-router.service"
    broken.write_text((SYSTEMD_DIR / "magstep-router.service").read_text())
    out = subprocess.run(
        ["systemd-analyze", "verify", "--man=no", str(broken)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode != 0 and INSTALLED_SCRIPT in out.stderr

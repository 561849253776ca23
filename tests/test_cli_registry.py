"""The ``mobigrasp`` command's registry: each service registers its class and its own tools as
entry points (``pyproject.toml``), the supervisor's list of services is the one list, and
``common/cli.py`` dispatches to them without importing a service."""

from __future__ import annotations

import subprocess
import sys

from common.cli import COMMANDS_GROUP, SERVICES_GROUP, registered
from common.runtime.service import Service
from common.runtime.supervisor import SERVICES
from tests.support.stack import ROOT


def test_every_service_is_registered_once_under_its_name():
    services = registered(SERVICES_GROUP)
    assert set(services) == set(SERVICES)
    for name, ep in services.items():
        cls = ep.load()
        assert issubclass(cls, Service) and cls.name == name, ep.value
        assert ep.value.startswith(f"services.{name}."), ep.value  # a service registers what is its own


def test_every_tool_loads_from_its_own_service():
    commands = registered(COMMANDS_GROUP)
    assert {"sim", "segment", "grasp", "map", "navigate", "calibrate", "voice"} <= set(commands)
    for name, ep in commands.items():
        assert callable(ep.load()), ep.value
        assert ep.value.split(".")[0] == "services" and ep.value.split(".")[1] in SERVICES, ep.value


def _mg(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "common.cli", *args], cwd=ROOT, capture_output=True, text=True, timeout=60)


def test_the_command_lists_and_dispatches_the_tools():
    top = _mg("--help")
    assert top.returncode == 0, top.stderr
    for name in ("estop", "grasp", "segment", "map", "sim", "up", "status"):
        assert name in top.stdout
    assert _mg("estop", "--help").returncode == 0  # defined before the module's entry point runs
    grasp = _mg("grasp", "--help")
    assert grasp.returncode == 0 and "--click" in grasp.stdout, grasp.stderr  # motion's tool, the shared prompt options
    bad = _mg("run", "nothing")
    assert bad.returncode == 2 and "safety" in bad.stderr  # the usage names every service, safety included

"""The deployment configs choose drivers one way: ``deploy/config/robot.yaml`` runs every service
it names on its hardware driver with no twin, ``robot-sim.yaml`` beside it is the same robot
computer in the twin; every service's settings (its ``service_args`` applied) load, so a
misspelt driver or setting fails here, not on the robot. Driver choices are checked against
their registries when settings load."""

from __future__ import annotations

import pytest
import yaml

from common.cli import SERVICES_GROUP, registered
from common.errors import ConfigError
from common.runtime.settings import describe_settings, load_settings
from common.runtime.supervisor import SupervisorSettings
from tests.support.stack import ROOT

CONFIGS = ROOT / "deploy/config"


def deployment(name: str) -> tuple[SupervisorSettings, dict]:
    """(the supervisor's settings, each listed service's settings with its service_args)."""
    supervisor = load_settings(SupervisorSettings, "supervisor", config_file=CONFIGS / name, env={})
    services = registered(SERVICES_GROUP)
    settings = {}
    for service in supervisor.services:
        cls = services[service].load().settings_type
        args = supervisor.service_args.get(service, [])
        assert all(a == "--set" for a in args[::2]) and len(args) % 2 == 0, f"{name}: {service}'s args are not --set pairs: {args}"
        settings[service] = load_settings(cls, service, env={}, overrides=args[1::2])
    return supervisor, settings


def drivers(settings) -> dict[str, str]:
    return {name: getattr(settings, name) for name in type(settings).model_fields if name.endswith("_driver")}


def test_the_robot_config_runs_hardware_drivers_and_no_twin():
    supervisor, settings = deployment("robot.yaml")
    assert "sim" not in supervisor.services
    chosen = {f"{service}.{name}": value for service, s in settings.items() for name, value in drivers(s).items()}
    assert chosen, "no service of the robot's set chooses a driver"
    on_the_twin = {key: value for key, value in chosen.items() if value == "sim" or value.endswith("-emulated")}
    assert not on_the_twin, f"robot.yaml leaves drivers on the twin: {on_the_twin}"
    assert settings["vision"].role == "capture"  # the GPU box segments
    assert settings["gripper"].can.interface == "socketcan"


def test_the_robot_sim_config_is_the_same_set_in_the_twin():
    robot, _ = deployment("robot.yaml")
    supervisor, settings = deployment("robot-sim.yaml")
    assert "sim" in supervisor.services and set(robot.services) <= set(supervisor.services)
    for service, s in settings.items():
        for name, value in drivers(s).items():
            assert value == "sim" or value.endswith("-emulated"), f"{service}.{name}={value} in the twin"


def test_every_example_config_loads():
    for path in sorted(CONFIGS.glob("*.yaml")):
        data = yaml.safe_load(path.read_text())
        if "services" in data:
            deployment(path.name)


def test_a_driver_is_checked_against_its_registry_when_settings_load():
    from services.base.config import BaseSettings
    from services.gripper.config import GripperSettings

    with pytest.raises(ConfigError, match="unknown lidar driver 'hokuyoo'; one of: hokuyo, sim, hokuyo-emulated"):
        load_settings(BaseSettings, "base", env={}, overrides=["lidar_driver=hokuyoo"])
    with pytest.raises(ConfigError, match="unknown gripper driver 'sim'"):
        load_settings(GripperSettings, "gripper", env={}, overrides=["gripper_driver=sim"])
    with pytest.raises(ConfigError, match="hokuyo.prt"):
        load_settings(BaseSettings, "base", env={}, overrides=["hokuyo.prt=/dev/x"])


def test_nested_driver_settings_from_every_layer(tmp_path):
    from services.base.config import BaseSettings

    config = tmp_path / "base.yaml"
    config.write_text("hokuyo:\n  port: tcp://192.168.0.10:10940\n  reconnect_s: 3\n")
    s = load_settings(BaseSettings, "base", config_file=config, env={"MOBIGRASP_BASE_HOKUYO__INTENSITIES": "true"},
                      overrides=["lidar_driver=hokuyo", "hokuyo.reconnect_s=2"])
    assert (s.lidar_driver, s.hokuyo.port, s.hokuyo.reconnect_s, s.hokuyo.intensities) == ("hokuyo", "tcp://192.168.0.10:10940", 2.0, True)
    listing = describe_settings(BaseSettings)
    assert "lidar_driver: hokuyo | sim | hokuyo-emulated = 'sim'" in listing and "hokuyo.port: str = '/dev/ttyACM0'" in listing

"""Keys, bus configuration and service settings: declared once, loopback by default, typed errors."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

from common.bus import BusConfig, keys
from common.bus.keys import InvalidKeyError
from common.errors import ConfigError
from common.runtime.settings import ServiceSettings, describe_settings, load_settings
from services.vision.config import VisionSettings
from tests.support.stack import ROOT


def test_every_key_is_under_mg_robot_and_unique():
    patterns = [k.pattern for k in keys.all_keys()]
    assert len(patterns) == len(set(patterns))
    assert all(p.startswith("mg/{robot}/") for p in patterns)


def test_no_key_is_written_as_a_literal_outside_keys_py():
    tracked = subprocess.run(["git", "ls-files", "common", "services", "bench"], cwd=ROOT, capture_output=True, text=True).stdout.split()
    offenders = []
    for name in tracked:
        if not name.endswith(".py") or name == "common/bus/keys.py":
            continue
        text = (ROOT / name).read_text()
        if re.search(r"""["']mg/[a-z{]""", text):
            offenders.append(name)
    assert offenders == []


@pytest.mark.parametrize("bad", ["a/b", "*", "**", "x$y", "", "q?", "#", "a" * 65])
def test_key_parts_that_would_change_the_key_are_rejected(bad):
    with pytest.raises(InvalidKeyError):
        keys.GRIPPER_STATE.key(bad)
    with pytest.raises(InvalidKeyError):
        keys.HEARTBEAT.key("mg1", service=bad or "", instance="i")


def test_key_needs_all_its_parts_and_no_others():
    assert keys.CAMERA_RGBD.key("mg1", camera="wrist") == "mg/mg1/vision/camera/wrist/rgbd"
    with pytest.raises(InvalidKeyError, match="needs camera="):
        keys.CAMERA_RGBD.key("mg1")
    with pytest.raises(InvalidKeyError, match="no part"):
        keys.JOINT_STATE.key("mg1", camera="wrist")
    assert keys.HEARTBEAT.wildcard("mg1") == "mg/mg1/health/*/*"
    assert keys.topic_for_key("mg/mg1/health/vision/h-1") is keys.HEARTBEAT


def test_bus_defaults_are_loopback_client_without_multicast():
    config = BusConfig.from_env({})
    z = config.to_zenoh()
    assert config.mode == "client" and config.connect == ("tcp/127.0.0.1:7447",)
    assert '"enabled":false' in z.get_json("scouting/multicast").replace(" ", "")
    assert z.get_json("connect/endpoints") == '["tcp/127.0.0.1:7447"]'


def test_bus_config_from_environment():
    config = BusConfig.from_env({"MOBIGRASP_ROBOT": "arm2", "MOBIGRASP_ZENOH_CONNECT": "tcp/127.0.0.1:1234, tcp/127.0.0.1:1235"})
    assert config.robot == "arm2" and config.connect == ("tcp/127.0.0.1:1234", "tcp/127.0.0.1:1235")
    with pytest.raises(ConfigError, match="endpoint"):
        BusConfig.from_env({"MOBIGRASP_ZENOH_CONNECT": "localhost:7447"})
    with pytest.raises(ConfigError, match="robot"):
        BusConfig.from_env({"MOBIGRASP_ROBOT": "a/b"})


def test_zenoh_file_is_the_base_and_only_explicit_settings_override_it(tmp_path: Path):
    conf = tmp_path / "z.json5"
    conf.write_text('{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:9000"] }, scouting: { multicast: { enabled: false } } }')
    from_file = BusConfig.from_env({"MOBIGRASP_ZENOH_CONFIG": str(conf)}).to_zenoh()
    assert from_file.get_json("connect/endpoints") == '["tcp/127.0.0.1:9000"]'
    overridden = BusConfig.from_env({"MOBIGRASP_ZENOH_CONFIG": str(conf), "MOBIGRASP_ZENOH_CONNECT": "tcp/127.0.0.1:9001"}).to_zenoh()
    assert overridden.get_json("connect/endpoints") == '["tcp/127.0.0.1:9001"]'
    with pytest.raises(ConfigError, match="no such file"):
        BusConfig.from_env({"MOBIGRASP_ZENOH_CONFIG": str(tmp_path / "missing.json5")}).to_zenoh()


def test_shipped_zenoh_configs_load_and_stay_on_loopback():
    for path in sorted((ROOT / "deploy" / "config").glob("*.json5")):
        if "example" in path.name:
            continue
        z = BusConfig(zenoh_config=path).to_zenoh()
        endpoints = z.get_json("connect/endpoints") + z.get_json("listen/endpoints")
        assert "127.0.0.1" in endpoints, path
        assert '"enabled":false' in z.get_json("scouting/multicast").replace(" ", ""), path


def test_settings_layers_file_then_env_then_cli(tmp_path: Path):
    f = tmp_path / "vision.yaml"
    f.write_text("heartbeat_period_s: 0.5\nrole: capture\nlog_format: text\n")
    env = {"MOBIGRASP_VISION_ROLE": "segment", "MOBIGRASP_VISION_HEARTBEAT_PERIOD_S": "0.25"}
    s = load_settings(VisionSettings, "vision", config_file=f, env=env, overrides=["heartbeat_period_s=2"])
    assert (s.role, s.heartbeat_period_s, s.log_format) == ("segment", 2.0, "text")


def test_bad_settings_name_the_setting(tmp_path: Path):
    with pytest.raises(ConfigError, match="heartbeat_period_s"):
        load_settings(ServiceSettings, "x", env={}, overrides=["heartbeat_period_s=-1"])
    with pytest.raises(ConfigError, match="unknown setting.*speed"):
        load_settings(ServiceSettings, "x", env={}, overrides=["speed=3"])
    with pytest.raises(ConfigError, match="field=value"):
        load_settings(ServiceSettings, "x", env={}, overrides=["oops"])
    bad = tmp_path / "bad.yaml"
    bad.write_text("- a list\n")
    with pytest.raises(ConfigError, match="mapping"):
        load_settings(ServiceSettings, "x", config_file=bad, env={})


def test_every_setting_is_documented():
    from common.runtime.supervisor import SupervisorSettings

    for cls in (ServiceSettings, VisionSettings, SupervisorSettings):
        for name, info in cls.model_fields.items():
            assert info.description, f"{cls.__name__}.{name} has no description"
        assert "heartbeat_period_s" in describe_settings(cls)


def test_ground_truth_is_read_by_no_service_and_sim_keys_only_by_drivers():
    tracked = subprocess.run(["git", "ls-files", "services"], cwd=ROOT, capture_output=True, text=True).stdout.split()
    for name in tracked:
        if not name.endswith(".py") or name.startswith("services/sim/"):
            continue
        text = (ROOT / name).read_text()
        assert "SIM_TRUTH" not in text, f"{name} reads ground truth"
        if "/drivers/" not in name:
            assert "keys.SIM_" not in text, f"{name} talks to the twin outside a driver"

"""Service processes, the supervisor and the deployed stack, driven through their command lines."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from common.bus import keys
from common.runtime.settings import ServiceSettings
from tests.support.stack import ROOT, free_port, wait_port

pytestmark = pytest.mark.slow

MG = [sys.executable, "-m", "common.cli"]


def test_bad_setting_exits_2_naming_it(child_env):
    out = subprocess.run([sys.executable, "-m", "services.gripper", "--set", "heartbeat_period_s=-1"], cwd=ROOT,
                         env=child_env, capture_output=True, text=True, timeout=30)
    assert out.returncode == 2 and "heartbeat_period_s" in out.stderr


def test_no_router_exits_3_naming_the_endpoint(child_env):
    port = free_port()
    env = {**child_env, "MOBIGRASP_ZENOH_CONNECT": f"tcp/127.0.0.1:{port}", "MOBIGRASP_GRIPPER_CONNECT_RETRY_S": "0.5"}
    out = subprocess.run([sys.executable, "-m", "services.gripper"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=30)
    assert out.returncode == 3 and f"127.0.0.1:{port}" in out.stderr


def test_print_settings_lists_units(child_env):
    out = subprocess.run([*MG, "run", "vision", "--print-settings"], cwd=ROOT, env=child_env, capture_output=True, text=True, timeout=30)
    assert out.returncode == 0 and "heartbeat_period_s: float = 0.1" in out.stdout and "role:" in out.stdout


async def _supervise_until_it_gives_up(bus, procs, tmp_path, settings: dict) -> list:
    """``mobigrasp up`` with these supervisor settings; its events until it gives up on the child."""
    config = tmp_path / "supervisor.yaml"
    config.write_text(yaml.safe_dump(settings))
    events = bus.subscribe(keys.SUPERVISOR_EVENTS, policy="fifo", depth=256)
    procs.start("-m", "common.cli", "up", "--no-router", "--config", str(config), name="supervisor")
    seen = []
    while not seen or seen[-1].event != "gave_up":
        seen.append(await events.recv(timeout_s=20))
    return seen


async def test_supervisor_restarts_a_crashed_service_with_backoff_and_reports_it(bus, procs, tmp_path):
    settings = {
        "services": ["crashy"], "modules": {"crashy": "common.testing"},
        "service_args": {"crashy": ["crashy", "--set", "crash_after_s=0.2"]},
        "backoff_initial_s": 0.2, "backoff_max_s": 0.4, "stable_after_s": 30, "max_quick_restarts": 3,
        "log_dir": str(tmp_path / "logs"),
    }
    seen = await _supervise_until_it_gives_up(bus, procs, tmp_path, settings)
    kinds = [e.event for e in seen]
    assert kinds[:3] == ["started", "exited", "restarting"]
    assert kinds.count("started") == 4 and kinds[-1] == "gave_up"  # 1 start + 3 restarts
    assert all(e.exit_code == 1 for e in seen if e.event == "exited")
    assert [e.backoff_s for e in seen if e.event == "restarting"] == [0.2, 0.4, 0.4]
    assert "crashy crashed on purpose" in (tmp_path / "logs" / "crashy.log").read_text()


async def test_supervisor_does_not_restart_a_service_with_bad_settings(bus, procs, tmp_path):
    """A ConfigError while the service starts (a missing checkpoint, say) exits 2, and the
    supervisor gives up at once: a restart would fail the same way."""
    settings = {"services": ["crashy"], "modules": {"crashy": "common.testing"}, "log_dir": str(tmp_path / "logs"),
                "service_args": {"crashy": ["crashy", "--set", "crash_after_s=0.1", "--set", "bad_settings=true"]}}
    seen = await _supervise_until_it_gives_up(bus, procs, tmp_path, settings)
    assert [e.event for e in seen] == ["started", "exited", "gave_up"]
    assert seen[1].exit_code == 2 and "bad settings" in seen[2].detail
    assert "settings are bad, on purpose" in (tmp_path / "logs" / "crashy.log").read_text()


def _status_until(env: dict[str, str], done, attempts: int = 30) -> list[dict]:
    """Run ``mobigrasp status --json`` until ``done(rows)`` holds; returns the last rows."""
    rows: list[dict] = []
    for _ in range(attempts):
        out = subprocess.run([*MG, "status", "--json", "--wait", "1.2"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=30)
        rows = json.loads(out.stdout) if out.returncode == 0 else []
        if done(rows):
            break
    return rows


async def test_two_services_talk_through_the_deployed_router(child_env, tmp_path):
    """Under the supervisor, as deployed: one service (prober) queries another (gripper)."""
    settings = {"services": ["gripper", "prober"], "modules": {"prober": "common.testing"},
                "service_args": {"prober": ["prober", "--set", "target=gripper"]}, "log_dir": str(tmp_path / "logs")}
    config = tmp_path / "supervisor.yaml"
    config.write_text(yaml.safe_dump(settings))
    port = free_port()
    env = {**child_env, "MOBIGRASP_ZENOH_CONNECT": f"tcp/127.0.0.1:{port}"}
    up = subprocess.Popen([*MG, "up", "--config", str(config)], cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                          stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        wait_port(port, 20)

        def prober_ready(rows: list[dict]) -> bool:
            return any(r["service"] == "prober" and r["state"] == "ready" for r in rows)

        rows = await asyncio.to_thread(_status_until, env, prober_ready)
        prober = next(r for r in rows if r["service"] == "prober")
        assert prober["state"] == "ready" and "gripper answered probe" in prober["detail"]
    finally:
        os.killpg(up.pid, signal.SIGTERM)
        assert up.wait(30) == 0


def test_the_robot_refuses_a_plain_listen_off_loopback(child_env, tmp_path):
    """deploy/robot --listen tcp/<LAN address> would carry commands in the clear: refused before
    anything starts (nothing is sent anywhere), unless --insecure says it is a lab bench."""
    env = {**child_env, "MOBIGRASP_RUN_DIR": str(tmp_path / "run")}
    done = subprocess.run(["deploy/robot", "--sim", "--listen", "tcp/robot.example:7447"], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 2 and "use tls/robot.example:<port>, or --insecure" in done.stderr
    assert not (tmp_path / "run" / "supervisor.pid").exists() and not (tmp_path / "run" / "security").exists()


def test_split_deployment_robot_and_gpu_node(child_env, tmp_path):
    """deploy/robot --sim (the robot computer's set in the twin, on its secure bus) and deploy/gpu-node
    on one machine, with the gpu-node certificate exported from the robot's: vision runs twice, in
    its two roles, the GPU box's as the gpu-node identity."""
    port = free_port()
    env = {**child_env, "MOBIGRASP_ZENOH_CONNECT": f"tls/127.0.0.1:{port}"}
    robot_env = {**env, "MOBIGRASP_RUN_DIR": str(tmp_path / "robot")}
    gpu_env = {k: v for k, v in env.items() if k != "MOBIGRASP_ZENOH_CONNECT"} | {"MOBIGRASP_RUN_DIR": str(tmp_path / "gpu")}
    robot = child_env["MOBIGRASP_ROBOT"]
    try:
        made = subprocess.run(["deploy/robot", "--sim"], cwd=ROOT, env=robot_env, capture_output=True, text=True, timeout=180)
        assert made.returncode == 0, made.stdout[-2000:] + made.stderr[-2000:]
        assert "log in: operator code" in made.stdout
        certs = tmp_path / "gpu-node-certs"
        subprocess.run([*MG, "security", "export", "gpu-node", "--robot", robot, "--dir", str(tmp_path / "robot" / "security" / robot),
                        "--out", str(certs)], cwd=ROOT, env=robot_env, check=True, capture_output=True, timeout=60)
        gpu = subprocess.run(["deploy/gpu-node", "--router", f"tls/127.0.0.1:{port}", "--security", str(certs)], cwd=ROOT, env=gpu_env,
                             capture_output=True, text=True, timeout=120)
        assert gpu.returncode == 0, gpu.stdout[-2000:] + gpu.stderr[-2000:]
        env["MOBIGRASP_SECURITY_DIR"] = str(tmp_path / "robot" / "security" / robot)  # the tools, as tools
        rows = _status_until(env, lambda rows: sum(r["service"] == "vision" and r["state"] != "unknown" for r in rows) >= 2)
        roles = sorted(r["detail"].rsplit("(role ", 1)[1].rstrip(")") for r in rows if r["service"] == "vision")
        assert roles == ["capture", "segment"]
        assert {"motion", "base", "gripper", "voice", "router"} <= {r["service"] for r in rows}
    finally:
        for run_env in (gpu_env, robot_env):
            subprocess.run(["deploy/down"], cwd=ROOT, env=run_env, capture_output=True, timeout=60)


async def _run_cli(env: dict[str, str], *args: str, timeout_s: float = 30) -> subprocess.CompletedProcess:
    return await asyncio.to_thread(subprocess.run, [*MG, *args], cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout_s)


async def test_deployed_stack_status_echo_hz_ping(robot, tmp_path):
    """`mobigrasp up` as deploy/up runs it: the router and two services, then the tools."""
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("MOBIGRASP_")}
    env.update(MOBIGRASP_ROBOT=robot, MOBIGRASP_ZENOH_CONNECT=f"tcp/127.0.0.1:{port}", PYTHONUNBUFFERED="1")
    log = open(tmp_path / "up.log", "wb")
    up = subprocess.Popen([*MG, "up", "--services", "gripper,motion", "--set", f'log_dir="{tmp_path}/logs"'], cwd=ROOT, env=env,
                          stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        wait_port(port, 20)
        rows: list[dict] = []
        for _ in range(30):  # until both services answer
            out = await _run_cli(env, "status", "--json", "--wait", "1.2")
            rows = json.loads(out.stdout) if out.returncode == 0 else []
            if {r["service"] for r in rows if r["alive"] and r["state"] != "unknown"} >= {"gripper", "motion", "supervisor"}:
                break
        services = {r["service"]: r for r in rows}
        assert {"router", "supervisor", "gripper", "motion"} <= set(services)
        # no twin in this stack: the gripper's (emulated) drive never boots (no encoder), and status says so
        for _ in range(10):
            if services["gripper"]["state"] == "fault":
                break
            rows = json.loads((await _run_cli(env, "status", "--json", "--wait", "1.2")).stdout)
            services = {r["service"]: r for r in rows}
        assert services["gripper"]["state"] == "fault" and "no_heartbeat" in services["gripper"]["detail"]

        ping = json.loads((await _run_cli(env, "ping", "motion", "--count", "10")).stdout)
        assert ping["lost"] == 0 and ping["rtt_p50_ms"] > 0

        echo = await _run_cli(env, "echo", "health/gripper/*", "--count", "1", "--timeout", "10")
        doc = yaml.safe_load(echo.stdout.split("---", 1)[1])
        assert doc["schema"] == "mg.Heartbeat.v1" and doc["message"]["service"] == "gripper"

        hz = json.loads((await _run_cli(env, "hz", "health/*/*", "--duration", "3.5", "--json")).stdout.splitlines()[-1])
        rates = {k.split("/")[3]: v["rate_hz"] for k, v in hz["keys"].items()}
        beat_hz = 1.0 / ServiceSettings.model_fields["heartbeat_period_s"].default  # 10 Hz: liveness within 0.5 s
        assert rates["gripper"] == pytest.approx(beat_hz, rel=0.2) and rates["motion"] == pytest.approx(beat_hz, rel=0.2)
    finally:
        os.killpg(up.pid, signal.SIGTERM)
        code = up.wait(30)
        log.close()
    assert code == 0
    text = (tmp_path / "up.log").read_text()
    assert "child stopped" in text


@pytest.mark.parametrize("flags", [(), ("--secure",)], ids=["plain", "secure"])
def test_the_demo_picks_up_the_default_object(child_env, tmp_path, flags):
    """The README's first command, as a user runs it: setup (already done: idempotent), the whole
    stack in the twin, the main job on the default prompt, everything stopped after; exit 0 only
    when held, with the outline and a wrist snapshot per phase. ``--secure``: the same over mutual
    TLS with the router's ACL, every process as its own identity."""
    port = free_port()
    scheme = "tls" if flags else "tcp"
    env = {**child_env, "MOBIGRASP_ZENOH_CONNECT": f"{scheme}/127.0.0.1:{port}", "MOBIGRASP_RUN_DIR": str(tmp_path / "run")}
    try:
        done = subprocess.run(["deploy/demo", *flags], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    finally:  # whatever happened, nothing of it stays running
        subprocess.run(["deploy/down"], cwd=ROOT, env=env, capture_output=True, timeout=60)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    result = json.loads(next(line for line in reversed(done.stdout.splitlines()) if line.startswith("{")))
    assert result["outcome"] == "succeeded" and result["held"]
    phases = [line.split()[3] for line in done.stdout.splitlines() if line.startswith("[") and " s] " in line]
    assert phases == ["locate", "ik", "plan", "precheck", "execute", "pregrasp", "approach", "grasp", "verify", "lift", "done"]
    snapshots = tmp_path / "run" / "demo"
    assert (snapshots / "00_selected.png").stat().st_size > 1000 and (snapshots / "11_done.png").exists()
    assert "mobigrasp stopped" in done.stdout and not (tmp_path / "run" / "supervisor.pid").exists()
    if flags:
        assert "mutual TLS" in done.stdout and (tmp_path / "run" / "security" / child_env["MOBIGRASP_ROBOT"] / "ca.pem").exists()
        router_log = (tmp_path / "run" / "logs" / "router.log").read_text()
        assert '"secure": true' in router_log and "access denied" not in router_log
        # each process was handed its own certificate only: not the CA's key, not another identity's
        master = tmp_path / "run" / "security" / child_env["MOBIGRASP_ROBOT"]
        used = {}
        for log_file in (tmp_path / "run" / "logs").glob("*.log"):
            for raw in log_file.read_text(errors="replace").splitlines():
                try:
                    line = json.loads(raw)
                except ValueError:  # not one of the JSON lines (a child's own print)
                    continue
                if isinstance(line, dict) and line.get("msg") in ("service starting", "router up"):
                    used[line.get("identity") or "router"] = Path(line["security_dir"])
        assert set(used) >= {"router", "supervisor", "sim", "safety", "vision", "motion", "base", "gripper", "console"}, used
        for identity, folder in used.items():
            if identity == "supervisor":  # the one that hands them out
                assert folder == master, folder
                continue
            assert folder == master / "processes" / identity, (identity, folder)
            assert sorted(p.name for p in (folder / "identities").iterdir()) == [identity]
            assert (folder / "ca.pem").is_file() and not (folder / "ca.key").exists()

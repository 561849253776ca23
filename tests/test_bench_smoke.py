"""Every benchmark and the README's calibration command run from a fresh shell, as the README
shows them: a clean environment (no ``MUJOCO_GL``, no ``PYTHONPATH``, nothing of this test
process), ``.venv/bin/python bench/<name>.py`` from the repository. Each benchmark runs a small
smoke size of its own and must end with its JSON report; the ones whose smallest run takes
minutes (their stacks drive the base or run chaos trials) are started far enough to show they
load and parse their options. The figures of a smoke run mean nothing: only that it ran."""

from __future__ import annotations

import json
import subprocess

import pytest

from tests.support.stack import ROOT

CLEAN_ENV = {"PATH": "/usr/local/bin:/usr/bin:/bin", "HOME": "/root", "LANG": "C.UTF-8"}

SMOKE = {
    "sim": ["--seconds", "2"],
    "bus": ["--n", "20", "--frames", "4", "--rounds", "1", "--tls"],
    "router": ["--seconds", "0.5", "--rounds", "1", "--hz", "50"],
    "motion": ["--targets", "5", "--seeds", "3-3", "--max-grasps", "1"],  # renders the scene in this process, grasps once
    "gripper": ["--cases", "1"],
    "flood": ["--seconds", "1"],
    "safety": ["--trials", "1", "--estop-reps", "1"],  # one chaos trial on a deployed stack, judged by the twin
}
OPTIONS_ONLY = ["base", "vision", "voice", "pick"]  # their smallest runs take a minute or more


def run(argv: list[str], timeout_s: float, program: str = ".venv/bin/python") -> subprocess.CompletedProcess:
    return subprocess.run([str(ROOT / program), *argv], cwd=ROOT, env=CLEAN_ENV, capture_output=True, text=True, timeout=timeout_s)


def test_every_benchmark_is_covered():
    benches = {p.stem for p in (ROOT / "bench").glob("*.py")} - {"__init__", "stack", "judge"}
    assert benches == set(SMOKE) | set(OPTIONS_ONLY)


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(SMOKE))
def test_a_smoke_run_from_a_fresh_shell(name):
    done = run([f"bench/{name}.py", *SMOKE[name]], timeout_s=300)
    assert done.returncode == 0, done.stderr[-3000:]
    report = json.loads(done.stdout.strip().splitlines()[-1])
    assert isinstance(report, dict) and report
    if name == "motion":  # the grasp trial ran: its scene was rendered in the benchmark's own process
        assert len(report["grasp_trials"]) == 1, report["grasp_trials"]


@pytest.mark.parametrize("name", OPTIONS_ONLY)
def test_the_long_benchmarks_load_from_a_fresh_shell(name):
    done = run([f"bench/{name}.py", "--help"], timeout_s=120)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "usage:" in done.stdout


@pytest.mark.slow
def test_the_readme_calibration_renders_from_a_fresh_shell():
    done = run(["calibrate", "hand-eye", "--twin", "--views", "6"], timeout_s=120, program=".venv/bin/mobigrasp")
    assert done.returncode == 0, done.stderr[-3000:]
    report = json.loads(done.stdout.strip().splitlines()[-1])
    assert report["views_used"] >= 3 and report["vs_description_mm"] < 5.0


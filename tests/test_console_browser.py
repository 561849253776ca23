"""The console end to end in headless Chromium (Debian's, driven by Playwright, no browser
download): the twin and every service as processes, the page opened as an operator would, an
object clicked in the live video, its outline seen, confirmed and picked up; in another run STOP
pressed during the motion, and the arm halts. Screenshots go to ``run/test-artifacts/console/``."""

from __future__ import annotations

import asyncio
import shutil
from pathlib import Path

import pytest

from common.bus import keys
from tests.support.stack import ROOT, free_port, object_truth, recv_until, wait_alive

pytestmark = [pytest.mark.slow, pytest.mark.skipif(shutil.which("chromium") is None, reason="needs Debian's chromium")]
ARTIFACTS = ROOT / "run" / "test-artifacts" / "console"
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync"]


OPERATOR_CODE = "browser-operator-1"
VIEWER_CODE = "browser-viewer-22"


async def _robot_with_console(bus, procs, seed: int) -> str:
    from tests.support.stack import grasp_stack

    await grasp_stack(bus, procs, seed=seed, sim_time=True)
    port = free_port()
    # every service on the twin's clock, as in a sim deployment: the console's frame age and the
    # deadlines of the goals it sends are on that clock
    procs.start("-m", "services.console", "--set", f"http_port={port}", "--set", "use_sim_time=true",
                "--set", f"operator_code={OPERATOR_CODE}", "--set", f"viewer_code={VIEWER_CODE}", name="console")
    await wait_alive(bus, "console", timeout_s=30)
    await recv_until(bus.subscribe(keys.HEARTBEAT, service="console", instance="*", policy="fifo"), lambda b: b.state == "ready", timeout_s=20)
    return f"http://127.0.0.1:{port}/"


def _click_of(seed: int, name: str) -> tuple[float, float]:
    """Where a person would click on ``name`` in the wrist camera at the robot's start."""
    from services.sim.truth import view, visible_objects

    _, _, geoms, twin = view(seed, settle_steps=300)
    return next(click for obj, _, click in visible_objects(twin, geoms) if obj.name == name)


async def _login(page, url: str, code: str) -> None:
    """To the login page first, as a person would: the pairing code, then the console's live video."""
    await page.goto(url)
    await page.wait_for_selector("#code", timeout=20_000)
    await page.fill("#code", code)
    await page.click("#enter")
    await page.wait_for_url("**/", timeout=20_000)
    await page.wait_for_load_state("load")
    await page.wait_for_function("state.frame !== null", timeout=20_000)  # live video on the canvas


async def _open(playwright, url: str):
    browser = await playwright.chromium.launch(executable_path=shutil.which("chromium"), args=CHROMIUM_ARGS)
    page = await browser.new_page(viewport={"width": 1280, "height": 900})
    await _login(page, url, OPERATOR_CODE)
    await page.click("#take")
    await page.wait_for_function("state.operator !== null && state.operator === state.me", timeout=5_000)
    return browser, page


async def _click_and_see_the_outline(page, x: float, y: float, shot: Path) -> None:
    box = await page.locator("#overlay").bounding_box()
    await page.mouse.click(box["x"] + x, box["y"] + y)
    await page.wait_for_function("state.outline.length > 8", timeout=20_000)
    assert float(await page.inner_text("#c2o")) > 0  # the click-to-outline time is shown
    assert 0 <= float(await page.inner_text("#age")) < 2000  # and the age of the frame on display
    await page.screenshot(path=str(shot))


async def _at_rest_and_stays(states, within_s: float) -> None:
    """The arm at rest within ``within_s`` of now (a jerk-limited halt: measured about 1.5 s with
    the browser, the twin and five services on two cores), then still 1.5 s later."""
    import time

    import numpy as np

    from common.robot import ROBOT

    n = len(ROBOT.joints)
    deadline = time.monotonic() + within_s
    while np.abs((state := await states.recv(timeout_s=2)).velocity[:n]).max() >= 0.01:
        assert time.monotonic() < deadline, f"still moving {within_s} s after STOP: {state.velocity}"
    rest = np.array(state.position[:n])
    await asyncio.sleep(1.5)
    assert np.abs(np.array((await states.recv(timeout_s=2)).position[:n]) - rest).max() < 2e-3  # and it stays


async def test_click_confirm_and_the_object_is_picked_up(bus, procs):
    from playwright.async_api import async_playwright

    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    url = await _robot_with_console(bus, procs, seed=3)
    x, y = await asyncio.to_thread(_click_of, 3, "obj1_block")
    before = await object_truth(bus, "obj1_block")
    async with async_playwright() as p:
        browser, page = await _open(p, url)
        watcher = await browser.new_page()  # a second viewer watches, logged in with the viewer code
        await _login(watcher, url, VIEWER_CODE)
        assert await watcher.is_hidden("#take")  # a viewer never takes control
        await _click_and_see_the_outline(page, x, y, ARTIFACTS / "01_outline.png")
        await watcher.wait_for_function("state.outline.length > 8", timeout=10_000)  # every viewer sees it
        assert "you watch" in await watcher.inner_text("#control")
        await page.click("#confirm")
        await page.wait_for_function("document.querySelector('#result').dataset.outcome !== undefined", timeout=120_000)
        await page.screenshot(path=str(ARTIFACTS / "02_done.png"))
        assert "succeeded (held)" in await page.inner_text("#result")
        phases = await page.eval_on_selector_all("#phases li", "els => els.map(e => e.dataset.phase)")
        assert phases[0] == "locate" and phases[-1] == "done" and "lift" in phases
        assert "ready" in await page.inner_text("#health")
        await browser.close()
    await asyncio.sleep(1.0)
    after = await object_truth(bus, "obj1_block")
    assert after.position_m[2] - before.position_m[2] > 0.07 and not after.crushed  # lifted with the arm


async def test_stop_halts_the_arm_during_the_grasp(bus, procs):
    from playwright.async_api import async_playwright

    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    url = await _robot_with_console(bus, procs, seed=3)
    x, y = await asyncio.to_thread(_click_of, 3, "obj1_block")
    states = bus.subscribe(keys.JOINT_STATE, policy="latest")
    estops = bus.subscribe(keys.ESTOP, policy="fifo")
    async with async_playwright() as p:
        browser, page = await _open(p, url)
        await _click_and_see_the_outline(page, x, y, ARTIFACTS / "11_outline.png")
        await page.click("#confirm")
        await page.wait_for_function("state.phases.some(p => p.phase === 'execute')", timeout=60_000)
        await asyncio.sleep(0.3)  # the arm is moving
        await page.click("#stop")
        estop = await estops.recv(timeout_s=5)
        assert estop.engaged and estop.source.startswith("console:")
        await _at_rest_and_stays(states, within_s=2.5)
        await page.wait_for_function("document.querySelector('#result').dataset.outcome !== undefined", timeout=20_000)
        await page.screenshot(path=str(ARTIFACTS / "12_stopped.png"))
        assert "succeeded" not in await page.inner_text("#result")
        assert "E-STOP engaged" in await page.inner_text("#error")
        await browser.close()


async def test_push_to_talk_from_the_page_reaches_voice(bus, procs, tmp_path):
    """Chromium's fake microphone plays a spoken command; the operator holds the talk button, the
    page streams it to the console, voice hears it, and the page shows what voice heard."""
    import wave

    from playwright.async_api import async_playwright

    from services.voice.synth import synthesize, with_noise

    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    wav = tmp_path / "command.wav"
    samples = with_noise(synthesize("grab the blue ball", "en-us"), 30, lead_s=0.3, tail_s=2.0)
    with wave.open(str(wav), "wb") as w:
        w.setnchannels(1), w.setsampwidth(2), w.setframerate(16000)
        w.writeframes(samples.tobytes())
    port = free_port()
    procs.start("-m", "services.console", "--set", f"http_port={port}", "--set", f"operator_code={OPERATOR_CODE}", name="console")
    procs.start("-m", "services.voice", name="voice")
    for name in ("console", "voice"):
        await wait_alive(bus, name, timeout_s=30)
    transcripts = bus.subscribe(keys.VOICE_TRANSCRIPT, policy="fifo")
    async with async_playwright() as p:
        browser = await p.chromium.launch(executable_path=shutil.which("chromium"), args=CHROMIUM_ARGS + [
            "--use-fake-ui-for-media-stream", "--use-fake-device-for-media-stream", f"--use-file-for-fake-audio-capture={wav}"])
        page = await browser.new_page()
        await page.goto(f"http://127.0.0.1:{port}/")
        await page.fill("#code", OPERATOR_CODE)
        await page.click("#enter")
        await page.wait_for_url("**/", timeout=20_000)
        await page.wait_for_load_state("load")
        await page.wait_for_function("state.me !== null", timeout=10_000)
        await page.click("#take")
        await page.wait_for_function("state.operator === state.me", timeout=5_000)
        box = await page.locator("#ptt").bounding_box()
        await page.mouse.move(box["x"] + 5, box["y"] + 5)
        await page.mouse.down()  # the fake microphone loops the file: hold for one pass of it
        await asyncio.sleep(len(samples) / 16000)
        await page.mouse.up()
        heard = await recv_until(transcripts, lambda t: t.intent is not None, timeout_s=20)
        assert heard.intent.action == "grasp" and heard.intent.object.kind == "ball", heard.text
        await page.wait_for_function("document.querySelector('#heard').textContent.includes('grasp')", timeout=5_000)
        await page.screenshot(path=str(ARTIFACTS / "21_heard.png"))
        await browser.close()

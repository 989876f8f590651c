"""`zee view` in a real headless Chromium against the real stack: page, 3D hand, a click that moves the hand.

Chromium is Debian's (`chromium`), installed by `.ci/run` (tests install nothing); the test skips where it is
absent. It is driven over the Chrome DevTools protocol
on a websocket, with the `websockets` client viser already depends on: no WebDriver, no extra package.
"""

from __future__ import annotations

import base64
import io
import itertools
import json
import subprocess
import time
import urllib.request
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("viser", reason="zee view needs viser (pip install viser)")

from conftest import catalog
from PIL import Image  # after the skip: PIL and websockets come with the viewer's dependencies
from statewatch import StateWatch
from websockets.sync.client import connect

from zee import bus
from zee.hands import bundled
from zee.model.hand import HandModel
from zee.stack import Stack

pytestmark = [pytest.mark.process, pytest.mark.timeout(600)]  # ~15 s alone; minutes on a host busy with other work

CHROMIUM = Path("/usr/bin/chromium")
# Headless on a machine without GPU or network: software WebGL (SwiftShader, opted in explicitly rather than
# through Chromium's deprecated silent fallback) and nothing that phones home.
CHROMIUM_FLAGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
    "--enable-unsafe-swiftshader", "--window-size=1280,900", "--hide-scrollbars",
]
HAND = "ff"
FIVE = bundled()["five_finger"]
SOURCE = f"{HAND}={FIVE[0]},{FIVE[1]}"
UNDRAWN = "grip"  # alive on the bus, but the viewer is not given its URDF
GRIPPER = bundled()["parallel_gripper"]
UNDRAWN_SOURCE = f"{UNDRAWN}={GRIPPER[0]},{GRIPPER[1]}"
ACTION = ("trig", ["index"])
BUTTON = "trig · index"


@pytest.fixture(scope="session")
def chromium() -> Path:
    if not CHROMIUM.exists():
        pytest.skip(f"no Chromium at {CHROMIUM}: install it with `apt-get install chromium` (.ci/run does)")
    return CHROMIUM


class Browser:
    """One headless Chromium page, driven over the DevTools protocol."""

    def __init__(self, binary: Path, profile: Path) -> None:
        profile.mkdir(parents=True, exist_ok=True)
        self.process = subprocess.Popen(
            [str(binary), *CHROMIUM_FLAGS, f"--user-data-dir={profile}", "--remote-debugging-port=0",
             "about:blank"], stdout=subprocess.DEVNULL, stderr=open(profile / "chromium.log", "wb"),  # noqa: SIM115
        )
        port_file = profile / "DevToolsActivePort"  # Chromium writes the port it picked here
        deadline = time.monotonic() + 30
        while not (port_file.exists() and len(port_file.read_text().split()) >= 2):  # port, then browser path
            if time.monotonic() > deadline or self.process.poll() is not None:
                raise RuntimeError(f"Chromium did not start; see {profile / 'chromium.log'}")
            time.sleep(0.05)
        port = int(port_file.read_text().split()[0])
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10) as reply:
            page = next(t for t in json.load(reply) if t["type"] == "page")
        self.ws = connect(page["webSocketDebuggerUrl"], max_size=None, open_timeout=10)
        self._ids = itertools.count(1)
        self.events: list[dict[str, Any]] = []
        for domain in ("Runtime", "Log", "Page"):
            self.call(f"{domain}.enable")

    def call(self, method: str, timeout: float = 180, **params: Any) -> dict[str, Any]:
        # 180 s: under two CPU hogs a starved Chromium took over 60 s to answer one evaluation.
        request = next(self._ids)
        self.ws.send(json.dumps({"id": request, "method": method, "params": params}))
        while True:
            message = json.loads(self.ws.recv(timeout=timeout))
            if message.get("id") == request:
                if "error" in message:
                    raise RuntimeError(f"{method}: {message['error']}")
                return message["result"]
            self.events.append(message)  # console messages, exceptions, page events

    def evaluate(self, expression: str) -> Any:
        result = self.call("Runtime.evaluate", expression=expression, returnByValue=True, awaitPromise=True)
        if "exceptionDetails" in result:
            raise RuntimeError(f"{expression}: {result['exceptionDetails']}")
        return result["result"].get("value")

    def wait_for(self, expression: str, timeout: float, what: str) -> Any:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            value = self.evaluate(expression)
            if value:
                return value
            time.sleep(0.2)
        text = self.evaluate("document.body ? document.body.innerText : ''")
        raise AssertionError(f"timed out waiting for {what}; page text:\n{text}")

    def click_button(self, label: str, timeout: float = 30) -> None:
        """Click the button's centre with real mouse events, once the page has stopped moving it.

        Panels grow while hands come and go; a click aimed before the layout settles lands beside the button.
        Settled is moving less than a pixel between two looks: the live figures beside it reflow the page by
        fractions of one (under two CPU hogs its centre never held still to the 1/64 px for 10 s), which no click
        on a button tens of pixels tall notices.
        """
        aim = (
            "(() => { const b = [...document.querySelectorAll('button')]"
            f".find(e => e.innerText.trim() === {json.dumps(label)});"
            " if (!b) return null; b.scrollIntoView({block: 'center'});"
            " const r = b.getBoundingClientRect(), x = r.x + r.width / 2, y = r.y + r.height / 2;"
            " return [x, y, b.contains(document.elementFromPoint(x, y))]; })()"
        )
        deadline = time.monotonic() + timeout
        previous = None
        while True:
            box = self.evaluate(aim)
            assert box is not None, f"no button {label!r} on the page"
            if box[2] and previous is not None and previous[2] and all(
                    abs(a - b) < 1.0 for a, b in zip(box[:2], previous[:2], strict=True)):
                break
            assert time.monotonic() < deadline, f"button {label!r} never stood still under the pointer: {box}"
            previous = box
            time.sleep(0.3)
        x, y, _ = box
        self.call("Input.dispatchMouseEvent", type="mouseMoved", x=x, y=y)
        for kind in ("mousePressed", "mouseReleased"):
            self.call("Input.dispatchMouseEvent", type=kind, x=x, y=y, button="left", clickCount=1)

    def screenshot(self, path: Path) -> np.ndarray:
        # A frame of software WebGL: on a host with both cores taken by others, over a minute has been seen.
        data = base64.b64decode(self.call("Page.captureScreenshot", timeout=180, format="png")["data"])
        path.write_bytes(data)
        return np.asarray(Image.open(io.BytesIO(data)).convert("RGB")).astype(int)

    def console_errors(self) -> list[str]:
        self.evaluate("0")  # drain pending events
        errors = []
        for event in self.events:
            method, params = event.get("method"), event.get("params", {})
            if method == "Runtime.consoleAPICalled" and params.get("type") in ("error", "assert"):
                errors.append(" ".join(str(a.get("value", a.get("description", ""))) for a in params["args"]))
            elif method == "Runtime.exceptionThrown":
                errors.append(json.dumps(params["exceptionDetails"])[:500])
            elif method == "Log.entryAdded" and params["entry"]["level"] == "error":
                errors.append(params["entry"]["text"])
        return errors

    def close(self) -> None:
        try:
            self.ws.close()
        finally:
            self.process.terminate()
            try:
                self.process.wait(10)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(5)


def wait_http(url: str, timeout: float, stack: Stack) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            with urllib.request.urlopen(url, timeout=2) as reply:
                if reply.status == 200:
                    return
        except OSError:
            stack._check_alive()  # fail at once if the viewer died
            time.sleep(0.2)
    raise TimeoutError(f"{url} did not answer within {timeout:g} s")


@contextmanager
def logs_on_failure(directory: Path, lines: int = 30) -> Iterator[None]:
    """Print the tail of every service log when the block fails (pytest shows it with the failure)."""
    try:
        yield
    except BaseException:
        for log in sorted(directory.glob("*.log")):
            tail = log.read_text(errors="replace").splitlines()[-lines:]
            print(f"--- {log.name}\n" + "\n".join(tail))
        raise


def hand_pixels(image: np.ndarray, canvas: tuple[float, float, float, float]) -> np.ndarray:
    """The middle of the 3D canvas, where the hand stands (corners hold viser's notices and the axes)."""
    x, y, w, h = (int(v) for v in canvas)
    return image[y + h // 8: y + h - h // 8, x + w // 5: x + w - w // 5]


def tip_orange(region: np.ndarray) -> int:
    r, g, b = region[..., 0], region[..., 1], region[..., 2]
    return int(np.sum((r > 170) & (g > 70) & (g < 200) & (b < 110) & (r - b > 100)))


@pytest.fixture()
def browser(chromium: Path, tmp_path: Path) -> Iterator[Browser]:
    page = Browser(chromium, tmp_path / "chromium-profile")
    try:
        yield page
    finally:
        page.close()


def test_viewer_shows_the_live_hand_and_a_click_moves_it(browser: Browser, tmp_path: Path) -> None:
    hand = HandModel(*FIVE)
    action = next(a for a in catalog("bundled:five_finger", HAND).actions if (a.name, a.elements) == ACTION)
    open_targets = {j: hand.joint[j].open for j in action.targets}
    http_port = bus.free_port()
    url = f"http://127.0.0.1:{http_port}/"
    logs = tmp_path / "logs"
    with Stack(bus.free_port(), log_dir=logs) as stack, logs_on_failure(logs):
        stack.extractor(SOURCE, UNDRAWN_SOURCE)
        stack.commander()
        # The undrawn hand comes first, so its panel is first: the drawn hand's actions must be open anyway.
        stack.hal_dummy(UNDRAWN_SOURCE, name="hal_grip")
        stack.add("viewer", "zee.viewer", ["--hand", SOURCE, "--http-port", str(http_port)])
        stack.wait_ready(UNDRAWN, 60)
        wait_http(url, 60, stack)
        browser.call("Page.navigate", url=url)
        browser.wait_for(f"(document.body?.innerText ?? '').includes('hand {UNDRAWN}')", 45, "the first hand's panel")
        stack.hal_dummy(SOURCE, name="hal_ff")
        stack.wait_ready(HAND, 60)
        assert stack.session is not None
        watch = StateWatch(stack.session, HAND)
        try:
            watch.reach(open_targets, 10)  # the dummy hand starts open

            browser.wait_for(f"(document.body?.innerText ?? '').includes('hand {HAND}')", 45, "the hand's panel")
            browser.wait_for(
                f"[...document.querySelectorAll('button')].some(b => b.innerText.trim() === {json.dumps(BUTTON)})",
                30, "the catalog's buttons")
            canvas = browser.wait_for(
                "(() => { const c = [...document.querySelectorAll('canvas')]"
                ".sort((a, b) => b.width * b.height - a.width * a.height)[0];"
                " if (!c) return null; const r = c.getBoundingClientRect();"
                " return r.width > 200 ? [r.x, r.y, r.width, r.height] : null; })()", 30, "the 3D canvas")

            # The hand is drawn: its orange fingertips stand in the middle of the 3D view.
            deadline = time.monotonic() + 60  # software WebGL on a loaded host draws its first frames late
            while True:
                before = browser.screenshot(tmp_path / "viewer-open.png")
                if tip_orange(hand_pixels(before, canvas)) > 40 or time.monotonic() > deadline:
                    break
                time.sleep(0.5)
            assert tip_orange(hand_pixels(before, canvas)) > 40, "no fingertip drawn in the 3D view"

            browser.click_button(BUTTON)
            browser.wait_for("/(sending|running) trig|succeeded/.test(document.body?.innerText ?? '')", 20,
                             "the viewer to take the click")
            # Behaviour on the bus, not on the page: the dummy HAL's state reaches the action's pose.
            watch.reach(action.targets, 20)
            browser.wait_for("(document.body?.innerText ?? '').includes('succeeded')", 20, "the goal's result")
            time.sleep(1.0)  # a few page frames for the pose to arrive
            shot = tmp_path / "viewer.png"
            after = browser.screenshot(shot)
            print(f"\nviewer screenshot: {shot}")
            changed = np.abs(hand_pixels(after, canvas) - hand_pixels(before, canvas)).sum(axis=2) > 60
            assert changed.sum() > 150, "the 3D hand did not move on the page"
            assert browser.evaluate("(document.body?.innerText ?? '').includes('trig · index to 100 %')")

            # A hand alive without a URDF given to the viewer is listed (and commandable), not drawn.
            assert browser.evaluate(f"(document.body?.innerText ?? '').includes('hand {UNDRAWN}')")
            assert browser.evaluate("(document.body?.innerText ?? '').includes('not drawn')")
            # A hand whose HAL dies leaves the page.
            stack.kill("hal_ff")
            browser.wait_for(f"!(document.body?.innerText ?? '').includes('hand {HAND}')", 10, "the dead hand to go")
            assert browser.console_errors() == []
        finally:
            watch.close()
